"""Random MDP graphs, the authors' CartPole tree and the graph helpers, checked against NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.gnn_executor.graphs import (
    DENSE_MAX_STATES,
    GRAPH_TYPES,
    CartpoleTree,
    cartpole_tree_mdp,
    dense_transitions,
    expected_successor,
    generate_mdp,
    graph_from_dense,
    max_edges,
)
from cnap_jax.gnn_executor.value_iteration import value_iteration

# Jitted, as eager execution compiles every op on its own.
generate = jax.jit(generate_mdp, static_argnums=(1, 2, 3))
run_value_iteration = jax.jit(value_iteration, static_argnums=1)


def numpy_transitions(graph):
    """[S, A, S] p(s' | s, a) rebuilt from the graph's edge list in NumPy."""
    table = np.zeros((graph.num_states, graph.num_actions, graph.num_states))
    mask = np.asarray(graph.edge_mask)
    np.add.at(
        table,
        (np.asarray(graph.receivers)[mask], np.asarray(graph.edge_actions)[mask], np.asarray(graph.senders)[mask]),
        np.asarray(graph.edges)[mask],
    )
    return table


@pytest.mark.parametrize("graph_type", GRAPH_TYPES)
def test_generated_mdps_are_padded_distributions_over_real_states(graph_type):
    max_states, max_actions = 12, 4
    graph = generate(jax.random.key(0), graph_type, max_states, max_actions, num_states=9, num_actions=3)
    num_edges = max_edges(graph_type, max_states, max_actions)
    assert graph.nodes.shape == (max_states, max_actions)
    for field in (graph.edges, graph.senders, graph.receivers, graph.edge_actions, graph.edge_mask):
        assert field.shape == (num_edges,)
    assert graph.senders.dtype == jnp.int32 and graph.edge_mask.dtype == jnp.bool_

    real_actions = 2 if graph_type == "binary" else 3
    expected_actions = (np.arange(max_states)[:, None] < 9) & (np.arange(max_actions)[None, :] < real_actions)
    np.testing.assert_array_equal(graph.node_mask, np.arange(max_states) < 9)
    np.testing.assert_array_equal(graph.action_mask, expected_actions)

    transitions = numpy_transitions(graph)
    # Every real (s, a) is a distribution over real states; padding has no mass.
    np.testing.assert_allclose(transitions.sum(-1), expected_actions.astype(float), atol=1e-6)
    assert np.all(transitions[:, :, 9:] == 0)
    np.testing.assert_allclose(dense_transitions(graph), transitions, atol=1e-7)
    # Padding edges carry no probability, and every real edge a positive one.
    assert np.all(np.asarray(graph.edges)[~np.asarray(graph.edge_mask)] == 0)
    assert np.all(np.asarray(graph.edges)[np.asarray(graph.edge_mask)] > 0)

    rewards = np.asarray(graph.nodes)
    assert np.all((rewards >= 0) & (rewards <= 1))
    assert np.all(rewards[~expected_actions] == 0)


def test_binary_moves_left_and_right_deterministically():
    graph = generate(jax.random.key(1), "binary", 5, 2)
    transitions = numpy_transitions(graph)
    left = [0, 0, 1, 2, 3]
    right = [1, 2, 3, 4, 4]
    np.testing.assert_allclose(transitions[:, 0], np.eye(5)[left])
    np.testing.assert_allclose(transitions[:, 1], np.eye(5)[right])


def test_erdos_renyi_density_and_batching():
    keys = jax.random.split(jax.random.key(2), 8)
    graphs = jax.jit(jax.vmap(lambda key: generate_mdp(key, "erdos_renyi", 20, 4, edge_probability=0.3)))(keys)
    assert graphs.nodes.shape == (8, 20, 4)
    successors_per_action = np.asarray(graphs.edge_mask).sum() / (8 * 20 * 4)
    # p * S random successors plus one guaranteed one, minus the chance they coincide.
    assert 0.3 * 20 < successors_per_action < 0.3 * 20 + 1
    first = generate(keys[0], "erdos_renyi", 20, 4, edge_probability=0.3)
    np.testing.assert_array_equal(first.senders, graphs.senders[0])
    np.testing.assert_allclose(first.edges, graphs.edges[0], rtol=1e-6)


def test_graph_from_dense_rejects_too_few_edge_slots():
    transitions = jnp.array([[[0.5, 0.5]], [[1.0, 0.0]]])
    with pytest.raises(ValueError, match="max_edges=2"):
        graph_from_dense(transitions, jnp.zeros((2, 1)), 0.9, max_edges=2)


def test_cartpole_tree_is_the_authors_pruned_depth_10_binary_tree():
    graph = cartpole_tree_mdp(0.9)
    assert graph.num_states == 1679 and graph.num_actions == 2
    successors = np.asarray(graph.senders).reshape(-1, 2)
    np.testing.assert_array_equal(successors[:3], [[1, 2], [3, 4], [5, 6]])
    terminal = np.all(successors == np.arange(graph.num_states)[:, None], axis=1)
    rewards = np.asarray(graph.nodes)
    np.testing.assert_array_equal(rewards[terminal], 0.0)
    np.testing.assert_array_equal(rewards[~terminal], ~terminal[successors[~terminal]])
    # Without pruning every level but the last would be full: 2^11 - 1 states.
    assert cartpole_tree_mdp(0.9, CartpoleTree(depth=3, threshold=10.0)).num_states == 15
    # The root earns 1 per step along the longest surviving path, then 0 forever.
    values, _ = run_value_iteration(graph, 12)
    longest = max(n for n in range(1, 11) if np.isclose(values[-1, 0], sum(0.9**t for t in range(n))))
    assert 5 <= longest <= 9


def test_large_graphs_take_the_expectation_over_their_edges():
    graph = cartpole_tree_mdp(0.9)
    assert graph.num_states > DENSE_MAX_STATES
    features = jax.random.normal(jax.random.key(0), (graph.num_states, 3))
    dense = np.einsum("sat,tf->saf", numpy_transitions(graph), np.asarray(features))
    np.testing.assert_allclose(expected_successor(graph, features), dense, rtol=1e-6)
