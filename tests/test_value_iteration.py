"""Exact value iteration and its greedy policy, checked against brute force in NumPy and by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.gnn_executor.graphs import GRAPH_TYPES, dense_transitions, generate_mdp, graph_from_dense
from cnap_jax.gnn_executor.value_iteration import bellman_backup, greedy_policy, value_iteration

# Jitted, as eager execution compiles every op on its own.
generate = jax.jit(generate_mdp, static_argnums=(1, 2, 3))
run_value_iteration = jax.jit(value_iteration, static_argnums=1)


def numpy_value_iteration(transitions, rewards, action_mask, discount, num_steps):
    """Brute-force value iteration with explicit loops over states, actions and successors."""
    num_states, num_actions = rewards.shape
    values = [np.zeros(num_states)]
    for _ in range(num_steps):
        previous = values[-1]
        new = np.zeros(num_states)
        for s in range(num_states):
            q = [
                rewards[s, a] + discount * sum(transitions[s, a, t] * previous[t] for t in range(num_states))
                for a in range(num_actions)
                if action_mask[s, a]
            ]
            new[s] = max(q) if q else 0.0
        values.append(new)
    return np.stack(values)

@pytest.mark.parametrize("graph_type", GRAPH_TYPES)
def test_value_iteration_and_its_greedy_policy_agree_with_numpy(graph_type):
    max_states, max_actions = 12, 4
    graph = generate(jax.random.key(0), graph_type, max_states, max_actions, num_states=9, num_actions=3)
    transitions, rewards = np.asarray(dense_transitions(graph)), np.asarray(graph.nodes)
    action_mask = np.asarray(graph.action_mask)
    values, steps_run = run_value_iteration(graph, 12)
    expected = numpy_value_iteration(transitions, rewards, action_mask, 0.9, 12)
    assert values.shape == (13, max_states) and int(steps_run) == 12
    np.testing.assert_allclose(values, expected, rtol=1e-5, atol=1e-5)
    q = np.where(action_mask, rewards + 0.9 * transitions @ expected[-1], -np.inf)
    policy = jax.jit(greedy_policy)(graph, values[-1])
    np.testing.assert_array_equal(np.asarray(policy)[:9], q.argmax(-1)[:9])


def test_chain_by_hand():
    # 0 -> 1 -> 2, and 2 loops on itself with reward 1; gamma = 1/2.
    transitions = jnp.array([[[0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0]], [[0.0, 0.0, 1.0]]])
    rewards = jnp.array([[0.0], [0.0], [1.0]])
    graph = graph_from_dense(transitions, rewards, 0.5, max_edges=4)
    values, _ = run_value_iteration(graph, 3)
    np.testing.assert_allclose(values, [[0, 0, 0], [0, 0, 1], [0, 0.5, 1.5], [0.25, 0.75, 1.75]])
    converged, steps_run = run_value_iteration(graph, 100, 1e-6)
    np.testing.assert_allclose(converged[-1], [0.5, 1.0, 2.0], atol=1e-5)
    assert 15 < int(steps_run) < 30


def test_two_state_loop_by_hand():
    # Action 0 stays, action 1 switches; staying in state 1 pays 2, switching from 0 pays 1.
    stay_or_switch = jnp.array([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [1.0, 0.0]]])
    rewards = jnp.array([[0.0, 1.0], [2.0, 0.0]])
    graph = graph_from_dense(stay_or_switch, rewards, 0.9, max_edges=5)
    values, _ = run_value_iteration(graph, 2)
    np.testing.assert_allclose(values, [[0, 0], [1, 2], [2.8, 3.8]], rtol=1e-6)
    np.testing.assert_allclose(bellman_backup(graph, jnp.array([19.0, 20.0])), [19.0, 20.0], rtol=1e-6)
    np.testing.assert_array_equal(greedy_policy(graph, jnp.array([19.0, 20.0])), [1, 0])
    assert graph.edge_mask.tolist() == [True] * 4 + [False]


def test_tolerance_freezes_converged_values():
    graph = generate(jax.random.key(4), "erdos_renyi", 10, 3)
    values, steps_run = run_value_iteration(graph, 200, 1e-3)
    steps_run = int(steps_run)
    assert 40 < steps_run < 200
    np.testing.assert_array_equal(values[steps_run:], np.broadcast_to(values[steps_run], values[steps_run:].shape))
    assert np.max(np.abs(values[steps_run] - values[steps_run - 1])) <= 1e-3
