"""Exact value iteration on :class:`~cnap_jax.gnn_executor.graphs.MDPGraph` MDPs, in JAX.

The Bellman optimality backup
``v_{t+1}(s) = max_a r(s, a) + gamma * sum_s' p(s' | s, a) v_t(s')``
runs from ``v_0 = 0`` for a fixed number of steps, or until the largest change of
a step falls below a tolerance; its trajectory ``v_0 .. v_T`` is the executor's
training target, and the greedy policy read from values is what its accuracy is
measured on.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from cnap_jax.gnn_executor.graphs import MDPGraph, expected_successor


def q_values(graph: MDPGraph, values: jax.Array) -> jax.Array:
    """Action values of one backup.

    Args:
      graph: the MDP.
      values: [S] v(s).

    Returns:
      [S, A] r(s, a) + gamma * sum_s' p(s' | s, a) v(s'); -inf on padding actions.
    """
    chex.assert_shape(values, (graph.num_states,))
    q = graph.nodes + graph.discount * expected_successor(graph, values)
    return jnp.where(graph.action_mask, q, -jnp.inf)


def bellman_backup(graph: MDPGraph, values: jax.Array) -> jax.Array:
    """One Bellman optimality backup: [S] v_t -> [S] v_{t+1}, 0 on padding states."""
    return jnp.where(graph.node_mask, jnp.max(q_values(graph, values), axis=-1), 0.0)


def greedy_policy(graph: MDPGraph, values: jax.Array) -> jax.Array:
    """[S] int32: argmax_a of the action values under ``values`` ([S])."""
    return jnp.argmax(q_values(graph, values), axis=-1).astype(jnp.int32)


def value_iteration(graph: MDPGraph, num_steps: int, tolerance: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """Runs value iteration from v_0 = 0.

    Args:
      graph: the MDP.
      num_steps: T, the static number of steps in the returned trajectory.
      tolerance: once a backup changes no value by more than this, iteration has
        converged and the later steps repeat the last values; 0 runs all T steps.

    Returns:
      values: [T + 1, S] v_0 .. v_T.
      steps_run: [] int32, how many backups were computed before convergence (T if
        it never converged).
    """

    def step(carry, _):
        values, converged, steps_run = carry
        backed_up = bellman_backup(graph, values)
        update = ~converged
        values = jnp.where(update, backed_up, values)
        steps_run = steps_run + update.astype(jnp.int32)
        converged = converged | (jnp.max(jnp.abs(backed_up - carry[0])) <= tolerance)
        return (values, converged, steps_run), values

    initial = jnp.zeros((graph.num_states,), jnp.float32)
    (_, _, steps_run), trajectory = jax.lax.scan(
        step, (initial, jnp.asarray(False), jnp.asarray(0, jnp.int32)), None, length=num_steps
    )
    return jnp.concatenate([initial[None], trajectory]), steps_run
