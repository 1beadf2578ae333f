"""The value-iteration executor: an encode-process-decode message-passing network.

Only the processor is reused by the agent, frozen, behind its own learned input,
edge and output projections, so it is a Flax module of its own and its parameters
are separable from the encoders and the decoder.

Interface for the agent
-----------------------
``processor_params, manifest = load_executor("erdos_renyi")`` (`cnap_jax.gnn_executor.storage`,
for this or another of ``cnap_jax.executors.SHIPPED_EXECUTORS``) loads a shipped, pretrained
processor: ``processor_params`` is the variables dict ``{"params": ...}`` of
``Processor(hidden=manifest["hidden"])``.

One round of the processor over the children of a fixed-branching planning tree,
where child ``k`` of a parent is the next state reached by its ``k``-th action::

    new_parent_h = tree_step(processor_params, parent_h, child_h, edge_h)
    # parent_h [P, H], child_h [P, K, H], edge_h [P, K, H] -> [P, H]
    # (or one parent: [H], [K, H], [K, H] -> [H])
    # = LayerNorm(parent_h + max_k MLP([parent_h, child_h[k], edge_h[k]]))

The same round over any padded graph, whose messages flow from senders to
receivers, aggregated by ``jax.ops.segment_max`` (0 for a node with no incoming
edge)::

    new_node_h = Processor(hidden).apply(
        processor_params, node_h, edge_h, senders, receivers, edge_mask)
    # node_h [N, H], edge_h [E, H], senders/receivers [E] int, edge_mask [E] bool
    # -> [N, H]

Both paths compute the same function with the same parameters: a tree level is
the graph whose edges run from each child to its parent.

How the executor runs one value-iteration step on an MDP
--------------------------------------------------------
The Bellman backup ``max_a r(s, a) + gamma E[v(s') | s, a]`` is an expectation over
successors followed by a max over actions, and the executor mirrors it with
per-action node copies:

1. encode: ``h(s) = W v_t(s) + b`` for every state (affine, see 2.), and an edge
   latent from ``(gamma, r(s, a))`` for every (s, a);
2. the action copy ``(s, a)`` receives the latents of its successors ``s'``
   weighted by ``p(s' | s, a)``: ``sum_s' p(s' | s, a) h(s')``, the expected
   successor latent. As the encoder is affine and the weights sum to 1, this is
   exactly the encoding of ``E[v_t(s') | s, a]``. In the agent's tree, the child
   predicted by the transition model takes this place;
3. process: one processor round from the A copies of each state to the state, so
   the max aggregation is the max over actions. Every state has the same A copies
   (padding actions masked), a fixed-branching level, so the executor runs the
   dense path (``Processor.tree``); it equals the segment_max round on the graph
   of copy -> state edges (tests check it) without that path's scatters, which
   make training several times slower on CPU;
4. decode: an MLP reads the change of value from the new state latent, and
   ``v_{t+1}(s) = v_t(s) + change``; the change shrinks as iteration converges,
   and so does the error it carries.
"""

from __future__ import annotations

import functools
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from cnap_jax.gnn_executor.graphs import MDPGraph, expected_successor, graph_from_dense


class Processor(nn.Module):
    """One message-passing round: max-aggregated MLP messages, residual, LayerNorm."""

    hidden: int = 50
    """H, the width of node, edge and message latents."""

    def setup(self):
        self.message_hidden = nn.Dense(self.hidden)
        self.message_out = nn.Dense(self.hidden)
        self.layer_norm = nn.LayerNorm()

    def _message(self, receiver_h: jax.Array, sender_h: jax.Array, edge_h: jax.Array) -> jax.Array:
        """[..., H] x 3 -> [..., H]: the message MLP over [h_receiver, h_sender, e]."""
        inputs = jnp.concatenate([receiver_h, sender_h, edge_h], axis=-1)
        return self.message_out(nn.relu(self.message_hidden(inputs)))

    def _update(self, node_h: jax.Array, aggregated: jax.Array) -> jax.Array:
        """[..., H] x 2 -> [..., H]: residual update followed by LayerNorm."""
        return self.layer_norm(node_h + aggregated)

    def __call__(
        self,
        node_h: jax.Array,
        edge_h: jax.Array,
        senders: jax.Array,
        receivers: jax.Array,
        edge_mask: jax.Array,
    ) -> jax.Array:
        """One round over a padded graph.

        Args:
          node_h: [N, H] node latents.
          edge_h: [E, H] edge latents.
          senders: [E] int, the node each message comes from.
          receivers: [E] int, the node each message goes to.
          edge_mask: [E] bool, False on padding edges, which send nothing.

        Returns:
          [N, H] updated node latents; a node without incoming edges aggregates 0.
        """
        num_nodes = node_h.shape[0]
        chex.assert_shape(node_h, (num_nodes, self.hidden))
        chex.assert_shape(edge_h, (senders.shape[0], self.hidden))
        chex.assert_equal_shape([senders, receivers, edge_mask])
        messages = self._message(node_h[receivers], node_h[senders], edge_h)
        messages = jnp.where(edge_mask[:, None], messages, -jnp.inf)
        aggregated = jax.ops.segment_max(messages, receivers, num_segments=num_nodes)
        num_incoming = jax.ops.segment_sum(edge_mask.astype(jnp.int32), receivers, num_segments=num_nodes)
        aggregated = jnp.where(num_incoming[:, None] > 0, aggregated, 0.0)
        return self._update(node_h, aggregated)

    def tree(
        self,
        parent_h: jax.Array,
        child_h: jax.Array,
        edge_h: jax.Array,
        child_mask: jax.Array | None = None,
    ) -> jax.Array:
        """One round over a fixed-branching tree level (see ``tree_step``).

        Args:
          parent_h: [P, H] parent latents.
          child_h: [P, K, H] latents of the K children of each parent.
          edge_h: [P, K, H] latents of the edges from each child to its parent.
          child_mask: [P, K] bool, False for padding children, which send nothing;
            all children are real if None.

        Returns:
          [P, H] updated parent latents; a parent without real children aggregates 0.
        """
        num_parents, num_children = child_h.shape[:2]
        chex.assert_shape(parent_h, (num_parents, self.hidden))
        chex.assert_shape([child_h, edge_h], (num_parents, num_children, self.hidden))
        if child_mask is None:
            child_mask = jnp.ones((num_parents, num_children), bool)
        chex.assert_shape(child_mask, (num_parents, num_children))
        parents = jnp.broadcast_to(parent_h[:, None, :], child_h.shape)
        messages = self._message(parents, child_h, edge_h)
        messages = jnp.where(child_mask[..., None], messages, -jnp.inf)
        aggregated = jnp.where(jnp.any(child_mask, axis=1)[:, None], jnp.max(messages, axis=1), 0.0)
        return self._update(parent_h, aggregated)


def tree_step(processor_params: Any, parent_h: jax.Array, child_h: jax.Array, edge_h: jax.Array) -> jax.Array:
    """The processor round on a planning tree, with max over the K children.

    Args:
      processor_params: ``{"params": ...}`` of a ``Processor``, e.g. from
        ``load_executor``; its width H is read from the latents.
      parent_h: [P, H] or [H] parent latents.
      child_h: [P, K, H] or [K, H] child latents, one child per action.
      edge_h: [P, K, H] or [K, H] latents of the child -> parent edges.

    Returns:
      [P, H] or [H]: LayerNorm(parent_h + max_k MLP([parent_h, child_h_k, edge_h_k])).
    """
    if parent_h.ndim == 1:
        return tree_step(processor_params, parent_h[None], child_h[None], edge_h[None])[0]
    processor = Processor(hidden=parent_h.shape[-1])
    return processor.apply(processor_params, parent_h, child_h, edge_h, method=Processor.tree)


def leaf_step(processor_params: Any, node_h: jax.Array) -> jax.Array:
    """The processor round for nodes without incoming messages: LayerNorm(node_h + 0).

    Args:
      processor_params: ``{"params": ...}`` of a ``Processor``.
      node_h: [..., H] latents of nodes that receive no message (a tree's leaves).

    Returns:
      [..., H] their updated latents, as the padded-graph path computes them.
    """
    processor = Processor(hidden=node_h.shape[-1])
    return processor.apply(processor_params, node_h, jnp.zeros_like(node_h), method=Processor._update)


class Executor(nn.Module):
    """Encode-process-decode network that predicts one value-iteration step."""

    hidden: int = 50
    """H, the width of all latents."""

    def setup(self):
        # Affine, so that the expectation of encoded successor values is the
        # encoding of their expected value (module docstring, step 2).
        self.value_encoder = nn.Dense(self.hidden)
        self.edge_encoder = nn.Dense(self.hidden)
        self.processor = Processor(self.hidden)
        self.decoder_hidden = nn.Dense(self.hidden)
        self.decoder_out = nn.Dense(1)

    def __call__(self, graph: MDPGraph, values: jax.Array) -> jax.Array:
        """Predicts v_{t+1} from v_t.

        Args:
          graph: the MDP.
          values: [S] v_t.

        Returns:
          [S] predicted v_{t+1} = v_t + decoded change; 0 on padding states.
        """
        chex.assert_shape(values, (graph.num_states,))
        state_h = self.value_encoder(values[:, None])
        copy_h = expected_successor(graph, state_h)
        edge_inputs = jnp.stack([jnp.broadcast_to(graph.discount, graph.nodes.shape), graph.nodes], axis=-1)
        edge_h = self.edge_encoder(edge_inputs)
        # The copies of each state are its children in a fixed-branching level
        # (module docstring, step 3).
        new_h = self.processor.tree(state_h, copy_h, edge_h, graph.action_mask)
        change = self.decoder_out(nn.relu(self.decoder_hidden(new_h)))[:, 0]
        return jnp.where(graph.node_mask, values + change, 0.0)


@functools.partial(jax.jit, static_argnums=1)
def init_executor(key: jax.Array, hidden: int) -> Any:
    """Fresh Executor variables ``{"params": ...}``; their shapes depend on H only."""
    # A two-state, one-action MDP is enough to trace the shapes.
    transitions = jnp.array([[[0.0, 1.0]], [[1.0, 0.0]]])
    graph = graph_from_dense(transitions, jnp.zeros((2, 1)), 0.9, max_edges=2)
    return Executor(hidden).init(key, graph, jnp.zeros((2,)))


def processor_params_of(executor_params: Any) -> Any:
    """The ``{"params": ...}`` of the Processor inside an Executor's variables."""
    return {"params": executor_params["params"]["processor"]}
