"""The value-iteration executor: an encode-process-decode message-passing network.

Only the processor is reused by the agent, frozen, behind its own learned input,
edge and output projections, so it is a Flax module of its own and its parameters
are separable from the encoders and the decoder.

Interface for the agent
-----------------------
``processor_params, manifest = load_executor("erdos_renyi")`` (or another of
``cnap_jax.executors.SHIPPED_EXECUTORS``) loads a shipped, pretrained processor: ``processor_params`` is the variables dict
``{"params": ...}`` of ``Processor(hidden=manifest["hidden"])``.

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
import hashlib
import importlib.resources
import json
import shutil
from pathlib import Path
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from cnap_jax.executors import SHIPPED_EXECUTORS, pretrain_command
from cnap_jax.failures import signals_held_back
from cnap_jax.gnn_executor.graphs import MDPGraph, expected_successor, graph_from_dense

MANIFEST_FILE = "manifest.json"
CHECKPOINT_DIR = "checkpoint"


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


class ExecutorLoadError(RuntimeError):
    """A pretrained executor is missing or unreadable; the message says how to rebuild it."""


def default_executor_root() -> Path:
    """The package's directory of shipped executors, ``cnap_jax/executors``."""
    return Path(str(importlib.resources.files("cnap_jax") / "executors"))


def params_sha256(params: Any) -> str:
    """A checksum of a parameter tree: its paths, shapes, dtypes and values."""
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        array = np.asarray(leaf)
        digest.update(f"{jax.tree_util.keystr(path)}:{array.shape}:{array.dtype}".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def save_executor(directory: Path, executor_params: Any, manifest: dict) -> dict:
    """Writes an orbax checkpoint of the Executor's variables and a JSON manifest, replacing both at once.

    Both are written beside the old ones first and then renamed into place with
    Ctrl-C and SIGTERM held back (`signals_held_back`), so that a save stopped
    midway leaves the old executor whole (only SIGKILL, or a failed rename, between the renames can part them).

    Args:
      directory: where to write ``checkpoint/`` and ``manifest.json`` (replaced).
      executor_params: the Executor's variables ``{"params": ...}``.
      manifest: JSON-serializable facts about the executor; must hold ``hidden``.

    Returns:
      The manifest as written, with the parameters' checksum added.
    """
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    checkpoint, manifest_path = directory / CHECKPOINT_DIR, directory / MANIFEST_FILE
    new_checkpoint, new_manifest = checkpoint.with_name(CHECKPOINT_DIR + ".new"), manifest_path.with_name(MANIFEST_FILE + ".new")
    old_checkpoint = checkpoint.with_name(CHECKPOINT_DIR + ".old")
    for leftover in (new_checkpoint, old_checkpoint):  # From a save that was killed.
        shutil.rmtree(leftover, ignore_errors=True)
    manifest = {**manifest, "params_sha256": params_sha256(executor_params)}
    params = jax.tree_util.tree_map(np.asarray, executor_params)
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(new_checkpoint, params)
    new_manifest.write_text(json.dumps(manifest, indent=2) + "\n")
    with signals_held_back():
        if checkpoint.exists():
            checkpoint.rename(old_checkpoint)
        new_checkpoint.rename(checkpoint)
        new_manifest.replace(manifest_path)
        shutil.rmtree(old_checkpoint, ignore_errors=True)  # Here: a signal held back arrives at the block's end.
    return manifest


def restore_executor(name: str, root: Path | None = None) -> tuple[Any, dict]:
    """Loads a pretrained Executor's variables and manifest.

    Args:
      name: the executor's directory under ``root``: a name in
        ``cnap_jax.executors.SHIPPED_EXECUTORS`` for the shipped ones.
      root: the directory holding executors; the package's own if None.

    Returns:
      (executor_params, manifest): the Executor's variables and the manifest dict.

    Raises:
      ExecutorLoadError: the files are missing, unreadable or fail their checksum.
    """
    directory = (default_executor_root() if root is None else Path(root)).absolute() / name
    manifest: Any = None  # What manifest.json holds, once read.

    def rebuild() -> str:
        """The command that rebuilds it where it is read from: the shipped one's, the one its manifest records, or a template."""
        if name in SHIPPED_EXECUTORS:
            command = pretrain_command(name)
        elif isinstance(manifest, dict) and isinstance(manifest.get("command"), str):
            command = manifest["command"]
        else:
            command = f"python -m cnap_jax.pretrain --graph {'|'.join(SHIPPED_EXECUTORS)}"
        return f"{command} --out {directory}"  # Last, so that it wins over an --out of the recorded command.

    try:
        manifest = json.loads((directory / MANIFEST_FILE).read_text())
        hidden = manifest["hidden"]
        abstract = jax.eval_shape(lambda: init_executor(jax.random.key(0), hidden))
        with ocp.StandardCheckpointer() as checkpointer:
            params = checkpointer.restore(directory / CHECKPOINT_DIR, abstract)
    except Exception as error:  # noqa: BLE001 - every failure means the same: rebuild.
        raise ExecutorLoadError(
            f"The pretrained executor {name!r} in {directory} is missing or corrupt "
            f"({type(error).__name__}: {error}); rebuild it with `{rebuild()}`."
        ) from error
    if params_sha256(params) != manifest.get("params_sha256"):
        raise ExecutorLoadError(
            f"The pretrained executor {name!r} in {directory} does not match the checksum "
            f"in its manifest; rebuild it with `{rebuild()}`."
        )
    return params, manifest


def load_executor(name: str, root: Path | None = None) -> tuple[Any, dict]:
    """Loads a pretrained processor for the agent.

    Args:
      name: a name in ``cnap_jax.executors.SHIPPED_EXECUTORS`` (or another executor under ``root``).
      root: the directory holding executors; the package's own if None.

    Returns:
      (processor_params, manifest): the ``{"params": ...}`` of
      ``Processor(hidden=manifest["hidden"])`` and the manifest dict (graph type,
      sizes, training steps, metrics, versions).

    Raises:
      ExecutorLoadError: the files are missing, unreadable or corrupt.
    """
    executor_params, manifest = restore_executor(name, root)
    return processor_params_of(executor_params), manifest
