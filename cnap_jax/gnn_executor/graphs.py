"""Random finite MDPs as padded, jraph-style graphs, generated in pure JAX.

An MDP with states ``s``, actions ``a``, transition probabilities ``p(s' | s, a)``,
rewards ``r(s, a)`` and a discount ``gamma`` is stored as an :class:`MDPGraph`: one
edge per transition ``(s, a) -> s'`` with ``p(s' | s, a) > 0``, padded to static
sizes so that graphs of one size batch under ``jax.vmap``. Padding has three
levels, each with its mask: states beyond ``num_states``, actions beyond
``num_actions`` (or beyond the two actions of a ``binary`` graph) and edges beyond
the number of transitions.

Graph types (``GRAPH_TYPES``); each one gives, per action, the set of states that
action may lead to, and the transition probabilities are random positive weights
on that set normalized per (state, action):

- ``erdos_renyi``: every (s, a) reaches every s' independently with probability
  ``edge_probability`` (directed, one draw per action); one uniformly drawn
  successor is always added, so no (s, a) is left without a successor.
- ``binary``: our CNAP-B graph, a bi-directional control line: states on a line, two
  actions, "left" to ``s - 1`` and "right" to ``s + 1``, staying put at the ends
  (the authors' CNAP-B graph is the depth-10 binary tree of the shipped ``cartpole_tree``).
  Each action has one successor, so these MDPs are deterministic.
- ``line``, ``grid``, ``star``, ``tree``: every action may lead to any neighbour of
  ``s`` in a path graph, a 4-neighbour grid (rows of ``ceil(sqrt(num_states))``
  states, the last row possibly short), a star centred on state 0, or a random
  recursive tree (the parent of ``s`` drawn uniformly from ``0 .. s - 1``). They
  test generalization beyond the two training types.

Rewards are drawn from U[0, 1] for every valid (s, a).

Beside the random types, ``cartpole_tree_mdp`` builds one fixed MDP: the authors' "cartpole
graph", the graph of their CNAP-B executor (``cnap_jax/executors/cartpole_tree``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import chex
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

GRAPH_TYPES = ("erdos_renyi", "binary", "line", "grid", "star", "tree")

# The two actions of a `binary` graph move left and right along the line.
BINARY_NUM_ACTIONS = 2

DENSE_MAX_STATES = 256
"""Above this many states, `expected_successor` sums over the edges instead of a dense table."""


@flax.struct.dataclass
class MDPGraph:
    """A finite MDP as a padded graph with one edge per transition (s, a) -> s'.

    Shapes: ``S`` states, ``A`` actions and ``E`` edges, all padded to static sizes.
    Padding edges point from state 0 to state 0 with probability 0, so they add
    nothing to an expectation; padding actions and states have reward 0.
    """

    nodes: jax.Array
    """[S, A] float32: r(s, a), the reward of each action copy of each state."""
    edges: jax.Array
    """[E] float32: p(s' | s, a), the probability of each transition edge."""
    senders: jax.Array
    """[E] int32: s', the successor state, whose value flows back along the edge."""
    receivers: jax.Array
    """[E] int32: s, the state in which the action is taken."""
    edge_actions: jax.Array
    """[E] int32: a, the action of the edge."""
    node_mask: jax.Array
    """[S] bool: which states are real, not padding."""
    action_mask: jax.Array
    """[S, A] bool: which (state, action) pairs are real; False on padding states."""
    edge_mask: jax.Array
    """[E] bool: which edges are real transitions."""
    discount: jax.Array
    """[] float32: the discount factor gamma."""

    @property
    def num_states(self) -> int:
        """S, the padded number of states."""
        return self.nodes.shape[0]

    @property
    def num_actions(self) -> int:
        """A, the padded number of actions."""
        return self.nodes.shape[1]


def dense_transitions(graph: MDPGraph) -> jax.Array:
    """[S, A, S] p(s' | s, a) scattered from the edges into a dense table.

    Expectations over successors are products with this table: for MDPs of up to a
    few hundred states a [S * A, S] matrix product beats a scatter of features over
    the edges by far (about 100x on CPU at 100 states x 20 actions). Under jit, XLA
    computes the table once where a loop or an unbatched ``vmap`` argument repeats
    it. Padding edges add 0.
    """
    table = jnp.zeros((graph.num_states, graph.num_actions, graph.num_states), jnp.float32)
    return table.at[graph.receivers, graph.edge_actions, graph.senders].add(graph.edges)


def expected_successor(graph: MDPGraph, state_features: jax.Array) -> jax.Array:
    """Expectation of per-state features over the successors of each (s, a).

    Args:
      graph: the MDP.
      state_features: [S, ...] features x(s') of each state.

    Returns:
      [S, A, ...] sum over s' of p(s' | s, a) x(s'); 0 for padding (s, a).
      Graphs of more than ``DENSE_MAX_STATES`` states sum over their edges instead.
    """
    chex.assert_axis_dimension(state_features, 0, graph.num_states)
    if graph.num_states > DENSE_MAX_STATES:
        # The dense table grows as S^2 A: for the 1679-state cartpole tree it would hold 5.6M
        # entries for 3358 edges.
        weights = graph.edges.reshape((-1,) + (1,) * (state_features.ndim - 1))
        segments = graph.receivers * graph.num_actions + graph.edge_actions
        summed = jax.ops.segment_sum(weights * state_features[graph.senders], segments, graph.num_states * graph.num_actions)
        return summed.reshape((graph.num_states, graph.num_actions) + state_features.shape[1:])
    # HIGHEST precision: value iteration's targets must stay exact on accelerators
    # whose default float32 matrix product rounds to TF32.
    return jnp.tensordot(
        dense_transitions(graph), state_features, axes=1, precision=jax.lax.Precision.HIGHEST
    )


def graph_from_dense(
    transitions: jax.Array,
    rewards: jax.Array,
    discount: float | jax.Array,
    max_edges: int,
    node_mask: jax.Array | None = None,
) -> MDPGraph:
    """Builds an :class:`MDPGraph` from dense transition and reward tables.

    Args:
      transitions: [S, A, S] p(s' | s, a); each valid (s, a) row sums to 1, padding
        rows (all zero) mark padding actions.
      rewards: [S, A] r(s, a).
      discount: gamma.
      max_edges: E, the static number of edge slots; must be at least the number of
        non-zero transitions (extra transitions would be dropped, so this is checked
        when the inputs are concrete).
      node_mask: [S] which states are real; all of them if None.

    Returns:
      The graph, with rewards zeroed outside the action mask.
    """
    num_states, num_actions = rewards.shape
    chex.assert_shape(transitions, (num_states, num_actions, num_states))
    if node_mask is None:
        node_mask = jnp.ones((num_states,), bool)
    chex.assert_shape(node_mask, (num_states,))
    is_edge = transitions > 0
    action_mask = jnp.any(is_edge, axis=-1) & node_mask[:, None]
    num_edges = jnp.sum(is_edge)
    if not isinstance(num_edges, jax.core.Tracer) and int(num_edges) > max_edges:
        raise ValueError(f"max_edges={max_edges} is below the {int(num_edges)} transitions of this MDP.")
    (flat_index,) = jnp.nonzero(is_edge.reshape(-1), size=max_edges, fill_value=0)
    receivers, edge_actions, senders = jnp.unravel_index(flat_index, is_edge.shape)
    edge_mask = jnp.arange(max_edges) < num_edges
    return MDPGraph(
        nodes=jnp.where(action_mask, rewards, 0.0).astype(jnp.float32),
        edges=jnp.where(edge_mask, transitions.reshape(-1)[flat_index], 0.0).astype(jnp.float32),
        senders=senders.astype(jnp.int32),
        receivers=receivers.astype(jnp.int32),
        edge_actions=edge_actions.astype(jnp.int32),
        node_mask=node_mask,
        action_mask=action_mask,
        edge_mask=edge_mask,
        discount=jnp.asarray(discount, jnp.float32),
    )


# Each adjacency function maps (key, S, A, num_states, num_actions, edge_probability)
# to a [S, A, S] bool table of the states each (s, a) may lead to; the caller masks
# padding states and actions.
AdjacencyFn = Callable[[jax.Array, int, int, jax.Array, jax.Array, float], jax.Array]


def _same_for_all_actions(neighbours: jax.Array, num_actions: int) -> jax.Array:
    """[S, S] neighbour table -> [S, A, S], as every action may reach every neighbour."""
    return jnp.broadcast_to(neighbours[:, None, :], (neighbours.shape[0], num_actions, neighbours.shape[1]))


def _erdos_renyi_adjacency(key, max_states, max_actions, num_states, num_actions, edge_probability):
    random_edges_key, guaranteed_key = jax.random.split(key)
    shape = (max_states, max_actions, max_states)
    random_edges = jax.random.bernoulli(random_edges_key, edge_probability, shape)
    guaranteed = jax.random.randint(guaranteed_key, shape[:2], 0, num_states)
    return random_edges | jax.nn.one_hot(guaranteed, max_states, dtype=bool)


def _binary_adjacency(key, max_states, max_actions, num_states, num_actions, edge_probability):
    del key, edge_probability
    states = jnp.arange(max_states)
    left = jnp.maximum(states - 1, 0)
    right = jnp.minimum(states + 1, num_states - 1)
    successors = jnp.stack([left, right], axis=1)  # [S, 2]
    adjacency = jax.nn.one_hot(successors, max_states, dtype=bool)
    return jnp.pad(adjacency, ((0, 0), (0, max_actions - BINARY_NUM_ACTIONS), (0, 0)))


def _line_adjacency(key, max_states, max_actions, num_states, num_actions, edge_probability):
    del key, num_states, num_actions, edge_probability
    states = jnp.arange(max_states)
    neighbours = jnp.abs(states[:, None] - states[None, :]) == 1
    return _same_for_all_actions(neighbours, max_actions)


def _grid_adjacency(key, max_states, max_actions, num_states, num_actions, edge_probability):
    del key, num_actions, edge_probability
    width = jnp.ceil(jnp.sqrt(num_states.astype(jnp.float32))).astype(jnp.int32)
    states = jnp.arange(max_states)
    row, column = states // width, states % width
    row_distance = jnp.abs(row[:, None] - row[None, :])
    column_distance = jnp.abs(column[:, None] - column[None, :])
    return _same_for_all_actions(row_distance + column_distance == 1, max_actions)


def _star_adjacency(key, max_states, max_actions, num_states, num_actions, edge_probability):
    del key, num_states, num_actions, edge_probability
    is_centre = jnp.arange(max_states) == 0
    neighbours = is_centre[:, None] ^ is_centre[None, :]
    return _same_for_all_actions(neighbours, max_actions)


def _tree_adjacency(key, max_states, max_actions, num_states, num_actions, edge_probability):
    del num_states, num_actions, edge_probability
    states = jnp.arange(max_states)
    parent = jnp.floor(jax.random.uniform(key, (max_states,)) * states).astype(jnp.int32)
    is_parent = (parent[:, None] == states[None, :]) & (states[:, None] > 0)
    return _same_for_all_actions(is_parent | is_parent.T, max_actions)


_ADJACENCY: dict[str, AdjacencyFn] = {
    "erdos_renyi": _erdos_renyi_adjacency,
    "binary": _binary_adjacency,
    "line": _line_adjacency,
    "grid": _grid_adjacency,
    "star": _star_adjacency,
    "tree": _tree_adjacency,
}


def max_edges(graph_type: str, max_states: int, max_actions: int) -> int:
    """E, the edge slots that a graph of this type and padded size can need.

    Args:
      graph_type: one of ``GRAPH_TYPES``.
      max_states: S.
      max_actions: A.

    Returns:
      An upper bound on the number of transitions: S * A * S for ``erdos_renyi``,
      one per (s, a) for ``binary``, twice the undirected edges of the graph per
      action otherwise (at most 2 (S - 1) for a path, star or tree, 4 S for a grid).
    """
    check_graph_type(graph_type)
    if graph_type == "erdos_renyi":
        return max_states * max_actions * max_states
    if graph_type == "binary":
        return max_states * BINARY_NUM_ACTIONS
    edges_per_state = 4 if graph_type == "grid" else 2
    return max_actions * edges_per_state * max_states


def check_graph_type(graph_type: str) -> None:
    """Raises ValueError unless ``graph_type`` is one of ``GRAPH_TYPES``."""
    if graph_type not in GRAPH_TYPES:
        raise ValueError(f"graph_type must be one of {GRAPH_TYPES}, got {graph_type!r}.")


def generate_mdp(
    key: jax.Array,
    graph_type: str,
    max_states: int,
    max_actions: int,
    num_states: int | jax.Array | None = None,
    num_actions: int | jax.Array | None = None,
    edge_probability: float = 0.5,
    discount: float = 0.9,
) -> MDPGraph:
    """Draws one random MDP of the given type, padded to static sizes.

    Args:
      key: PRNG key.
      graph_type: one of ``GRAPH_TYPES`` (static).
      max_states: S, the padded number of states (static, at least 2).
      max_actions: A, the padded number of actions (static; at least 2 for
        ``binary``).
      num_states: how many states are real, 2 <= num_states <= S; may be traced, so
        that graphs of different sizes share one padded shape. S if None.
      num_actions: how many actions are real, 1 <= num_actions <= A; may be traced.
        A if None; ignored by ``binary``, which always has two.
      edge_probability: p of ``erdos_renyi``; unused by the other types.
      discount: gamma.

    Returns:
      The MDP, with E = ``max_edges(graph_type, S, A)`` edge slots.
    """
    check_graph_type(graph_type)
    if max_states < 2:
        raise ValueError(f"max_states must be at least 2, got {max_states}.")
    if graph_type == "binary" and max_actions < BINARY_NUM_ACTIONS:
        raise ValueError(f"a binary graph needs max_actions >= 2, got {max_actions}.")
    num_states = jnp.asarray(max_states if num_states is None else num_states, jnp.int32)
    num_actions = jnp.asarray(max_actions if num_actions is None else num_actions, jnp.int32)
    if graph_type == "binary":
        num_actions = jnp.asarray(BINARY_NUM_ACTIONS, jnp.int32)
    adjacency_key, weights_key, rewards_key = jax.random.split(key, 3)

    node_mask = jnp.arange(max_states) < num_states
    action_mask = node_mask[:, None] & (jnp.arange(max_actions) < num_actions)[None, :]
    adjacency = _ADJACENCY[graph_type](
        adjacency_key, max_states, max_actions, num_states, num_actions, edge_probability
    )
    adjacency = adjacency & action_mask[:, :, None] & node_mask[None, None, :]
    # 1 - U[0, 1) is in (0, 1]: every allowed transition gets a positive weight.
    weights = jnp.where(adjacency, 1.0 - jax.random.uniform(weights_key, adjacency.shape), 0.0)
    transitions = weights / jnp.maximum(jnp.sum(weights, axis=-1, keepdims=True), 1e-30)
    rewards = jax.random.uniform(rewards_key, (max_states, max_actions))
    return graph_from_dense(
        transitions, rewards, discount, max_edges(graph_type, max_states, max_actions), node_mask
    )


@dataclasses.dataclass(frozen=True)
class CartpoleTree:
    """The settings of the authors' cartpole graph (their executor pre-training's defaults)."""

    depth: int = 10
    """Levels of children below the root; the last level is terminal."""
    delta: float = 0.1
    """Each action moves the position by +delta (action 0) or -delta (action 1) ..."""
    acceleration: float = 0.05
    """... after the position has drifted to position * (1 + acceleration)."""
    threshold: float = 0.5
    """A state whose position leaves [-threshold, threshold] is terminal."""


@functools.cache
def cartpole_tree_tables(tree: CartpoleTree = CartpoleTree()) -> tuple[np.ndarray, np.ndarray]:
    """The authors' cartpole graph as numpy tables: successors `[S, 2]` int32 and rewards `[S, 2]`.

    A binary tree grown from position 0: every non-terminal state has two children, one per
    action. A terminal state (out of bounds, or on the last level) stays where it is under
    both actions with reward 0; a non-terminal state's action earns 1 if it leads to a
    non-terminal state, else 0. Depth 10 gives 1679 states (the bounds prune the tree).
    """
    positions, terminal, successors = [0.0], [False], {}
    frontier = [0]
    for level in range(tree.depth):
        next_frontier = []
        for state in frontier:
            drifted = positions[state] * (1.0 + tree.acceleration)
            successors[state] = []
            for move in (tree.delta, -tree.delta):
                child = len(positions)
                positions.append(drifted + move)
                terminal.append(level == tree.depth - 1 or abs(drifted + move) > tree.threshold)
                successors[state].append(child)
                if not terminal[child]:
                    next_frontier.append(child)
        frontier = next_frontier
    states = np.arange(len(positions))
    table = np.stack([successors.get(state, [state, state]) for state in states]).astype(np.int32)
    is_terminal = np.asarray(terminal)
    rewards = (~is_terminal[:, None] & ~is_terminal[table]).astype(np.float32)
    return table, rewards


def cartpole_tree_mdp(discount: float = 0.9, tree: CartpoleTree = CartpoleTree()) -> MDPGraph:
    """The authors' cartpole graph (`cartpole_tree_tables`) as a deterministic MDP, one edge per (s, a).

    Args:
      discount: gamma.
      tree: the tree's settings.

    Returns:
      The MDP, with S = the tree's states, A = 2 and E = 2 S; nothing is padded.
    """
    successors, rewards = cartpole_tree_tables(tree)
    num_states, num_actions = successors.shape
    return MDPGraph(
        nodes=jnp.asarray(rewards),
        edges=jnp.ones((num_states * num_actions,), jnp.float32),
        senders=jnp.asarray(successors.reshape(-1)),
        receivers=jnp.asarray(np.repeat(np.arange(num_states, dtype=np.int32), num_actions)),
        edge_actions=jnp.asarray(np.tile(np.arange(num_actions, dtype=np.int32), num_states)),
        node_mask=jnp.ones((num_states,), bool),
        action_mask=jnp.ones((num_states, num_actions), bool),
        edge_mask=jnp.ones((num_states * num_actions,), bool),
        discount=jnp.asarray(discount, jnp.float32),
    )
