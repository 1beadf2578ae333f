"""The CNAP agent: encoder, transition model, sampled planning tree, frozen executor, heads.

For one observation (unbatched; the PPO loop vmaps):

1. z = Encoder(obs) `[k]`.
2. The planning tree: from the root z, every node of depth < d expands K actions chosen by
   the sampler, `[K, D, N]` one-hots, and its children are `z + T(z, a)` (the transition
   model). Level l holds K^l nodes, so the tree costs K + ... + K^d transition calls.
3. The executor: learned projections map every node's z to a latent `[H]` and every edge's
   [action one-hots, gamma] to `[H]`; the frozen pre-trained processor then runs d
   synchronous rounds over the tree, each parent taking the max over its K children's
   messages (the dense fixed-branching path); a learned projection maps the root's latent
   to X_s `[k]`.
4. Linear policy (D x N logits) and value heads read [z, X_s].

Two ablations (`CNAPNetwork.planning`): 'zeroed' grows the tree but the heads read [z, 0]
(same parameters at initialization as CNAP's), and 'none' grows no tree and the heads read z
alone: the PPO Baseline with CNAP's pre-trained encoder and TransE loss.

The transition model is trained with the PPO loss's gradients and a TransE contrastive loss
on the rollout's (s, a, s') (`auxiliary_loss`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import chex
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from cnap_jax.agents import samplers
from cnap_jax.agents.networks import AgentOutput, Encoder, Params, PolicyValueHeads
from cnap_jax.gnn_executor.processor import leaf_step, tree_step


@dataclasses.dataclass(frozen=True)
class TreeSpec:
    """Static shape of the planning tree and how it is sampled."""

    action_dim: int
    """D, action dimensions."""
    num_bins: int
    """N, bins per dimension."""
    num_neighbours: int
    """K, children per node (N^D for expand_all)."""
    depth: int
    """d, tree depth, which is also the number of processor rounds."""
    samplers: tuple[str, ...]
    """Names in `samplers.SAMPLERS`: one, or several trained side by side as lanes (see `CNAPNetwork`)."""
    gumbel_temperature: float
    """Softmax temperature of the Gumbel samplers."""
    gamma: float
    """Discount written on every edge, as in the executor's pretraining."""


class SharedInputDense(nn.Module):
    """`nn.Dense` over [shared, own] (or [own, shared]) inputs of many rows, without the concatenation.

    Each of a node's K children reads the same `shared` features `[P, S]` beside its own
    `[P, K, F]`. The shared rows of the kernel meet them once per node instead of once per
    child, and the `[P, K, S + F]` concatenation, the largest array of the tree, is never
    built. Same parameters, initialization and output as `nn.Dense(features)` over the
    concatenation.
    """

    features: int
    shared_first: bool = True
    """Where the shared inputs sit in the concatenation the kernel's rows follow."""

    @nn.compact
    def __call__(self, shared: jax.Array, own: jax.Array) -> jax.Array:
        num_shared, num_own = shared.shape[-1], own.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (num_shared + num_own, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        shared_kernel, own_kernel = (
            (kernel[:num_shared], kernel[num_shared:]) if self.shared_first else (kernel[num_own:], kernel[:num_own])
        )
        return (shared @ shared_kernel + bias)[:, None] + own @ own_kernel


class Transition(nn.Module):
    """T: the change of embedding of K children `[P, K, k]` from [z `[P, k]`, action one-hots `[P, K, D*N]`].

    A 3-layer MLP with LayerNorm before the last layer, as in XLVIN; the next embedding is
    `z + T([z, a])`.
    """

    hidden_size: int
    embedding_size: int

    @nn.compact
    def __call__(self, z: jax.Array, actions: jax.Array) -> jax.Array:
        x = nn.relu(SharedInputDense(self.hidden_size, name="Dense_0")(z, actions))
        x = nn.relu(nn.Dense(self.hidden_size, name="Dense_1")(x))
        return nn.Dense(self.embedding_size, name="Dense_2")(nn.LayerNorm()(x))


class CNAPNetwork(nn.Module):
    """All trainable parts of CNAP; the processor's parameters come in frozen.

    With several samplers (sampler lanes), the network holds every sampler's layers and a
    variable `lanes/sampler_choice` `[L]`, the one-hot of the sampler this copy of the
    parameters plans with. Every sampler draws from the same keys and the chosen one's draw
    is kept: outputs and gradients are those of a network with that sampler alone, and the
    other samplers' layers get zero gradients. Parameters vmapped over seeds can then train
    L samplers in one program, each seed with its own choice (`CNAPAgent.init`'s `lane`).
    """

    tree: TreeSpec
    hidden_size: int
    embedding_size: int
    transition_hidden_size: int
    executor_hidden_size: int
    policy_init: str = "orthogonal"
    """Init of the policy head (`PolicyValueHeads.policy_init`)."""
    planning: str = "executor"
    """What the heads read beside z: 'executor' X_s, 'zeroed' zeros, 'none' nothing (no tree)."""

    def setup(self):
        tree = self.tree
        self.encoder = Encoder(self.hidden_size, self.embedding_size)
        self.transition = Transition(self.transition_hidden_size, self.embedding_size)
        self.heads = PolicyValueHeads(tree.action_dim, tree.num_bins, self.policy_init)
        self.node_projection = nn.Dense(self.executor_hidden_size)
        self.edge_projection = SharedInputDense(self.executor_hidden_size, shared_first=False)
        self.output_projection = nn.Dense(self.embedding_size)
        for name in tree.samplers:
            for layer_name, layer in samplers.SAMPLERS[name].layers(tree.action_dim, tree.num_bins).items():
                # The registry's name becomes the attribute's, and so the parameters' name.
                setattr(self, layer_name, layer)
        if len(tree.samplers) > 1:
            self.sampler_choice = self.variable("lanes", "sampler_choice", lambda: jax.nn.one_hot(0, len(tree.samplers)))

    def next_embedding(self, z: jax.Array, one_hots: jax.Array) -> jax.Array:
        """The children z' = z + T(z, a) `[P, K, k]` of embeddings `[P, k]` along actions `[P, K, D, N]`."""
        flat_actions = one_hots.reshape(one_hots.shape[:-2] + (-1,))
        return z[:, None] + self.transition(z, flat_actions)

    def expand(self, parents: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The children `[P, K, k]` of nodes `[P, k]` and their actions' one-hots `[P, K, D, N]`."""
        tree = self.tree
        node_keys = jax.random.split(key, parents.shape[0])
        draws = []
        for name in tree.samplers:
            spec = samplers.SAMPLERS[name]
            sampler = functools.partial(
                spec.draw, num_neighbours=tree.num_neighbours, action_dim=tree.action_dim, num_bins=tree.num_bins
            )
            draws.append(jax.vmap(sampler)(node_keys, spec.inputs(self, parents)))
        one_hots = draws[0]
        if len(draws) > 1:
            # Weights of exactly 1 and 0: the sum is the chosen draw, bit for bit.
            choice = jax.lax.stop_gradient(self.sampler_choice.value)
            one_hots = sum(weight * draw for weight, draw in zip(choice, draws))
        children = self.next_embedding(parents, one_hots)
        return children, one_hots

    def grow_tree(self, obs: jax.Array, key: jax.Array) -> PlanningTree:
        """Encodes obs and grows its planning tree, projected to the executor's width."""
        tree = self.tree
        K = tree.num_neighbours
        z = self.encoder(obs)
        levels = [z[None]]  # level l: [K^l, k]
        level_one_hots = []  # level l >= 1: [K^l, D, N], the action that led to each node
        edge_latents = []  # level l < d: [K^l, K, H]
        for level_key in jax.random.split(key, tree.depth):
            children, one_hots = self.expand(levels[-1], level_key)
            levels.append(children.reshape(-1, self.embedding_size))
            level_one_hots.append(one_hots.reshape((-1,) + one_hots.shape[2:]))
            # Edge inputs are [action one-hots, gamma]; gamma is shared by a parent's K edges.
            gamma = jnp.full((one_hots.shape[0], 1), tree.gamma)
            edge_latents.append(self.edge_projection(gamma, one_hots.reshape(one_hots.shape[:2] + (-1,))))

        root_actions = jnp.argmax(level_one_hots[0], axis=-1)  # [K, D]
        same_action = jnp.all(root_actions[:, None] == root_actions[None], axis=-1)
        diagnostics = {
            # The fraction of the root's K expansions that are distinct action vectors.
            "sampler_distinct_fraction": (1.0 / same_action.sum(axis=1)).sum() / K,
            "tree_child_distance": jnp.linalg.norm(levels[1] - z, axis=-1).mean(),
        }
        return PlanningTree(
            embedding=z,
            node_embeddings=levels,
            node_actions=level_one_hots,
            node_latents=[self.node_projection(nodes) for nodes in levels],
            edge_latents=edge_latents,
            diagnostics=diagnostics,
        )

    def read_out(self, z: jax.Array, root_latent: jax.Array | None) -> tuple[jax.Array, jax.Array]:
        """Policy logits `[D, N]` and value `[]` from z `[k]` and the executed root latent `[H]`
        (None: the executor's output zeroed, the heads read [z, 0])."""
        planned = jnp.zeros_like(z) if root_latent is None else self.output_projection(root_latent)
        return self.heads(jnp.concatenate([z, planned]))

    def read_embedding(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Policy logits `[D, N]` and value `[]` from z alone (`planning` 'none')."""
        return self.heads(self.encoder(obs))

    def __call__(self, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Initializes every parameter (the executor's rounds are left out: they are frozen)."""
        if self.planning == "none":
            tree = self.tree
            # The transition model, trained by the TransE loss alone, needs its parameters.
            self.next_embedding(self.encoder(obs)[None], jnp.zeros((1, 1, tree.action_dim, tree.num_bins)))
            return self.read_embedding(obs)
        planning_tree = self.grow_tree(obs, key)
        return self.read_out(planning_tree.embedding, planning_tree.node_latents[0][0])

    def transition_embeddings(self, obs: jax.Array, one_hots: jax.Array, next_obs: jax.Array):
        """z(s), the predicted z(s) + T(z(s), a) and the true z(s'), each `[k]`."""
        z = self.encoder(obs)
        return z, self.next_embedding(z[None], one_hots[None, None])[0, 0], self.encoder(next_obs)


@flax.struct.dataclass
class PlanningTree:
    """A grown planning tree, ready for the executor.

    Node j of level l + 1 is child j % K of node j // K of level l.

    Attributes:
      embedding: `[k]` the root's embedding z.
      node_embeddings: per level l = 0..d, `[K^l, k]` embeddings (the transition model's
        predictions below the root).
      node_actions: per level l = 1..d, `[K^l, D, N]` one-hots of the action that led to
        each node from its parent.
      node_latents: per level l = 0..d, `[K^l, H]` projected node embeddings.
      edge_latents: per level l = 0..d-1, `[K^l, K, H]` projected edges from each node of
        level l to its K children.
      diagnostics: sampler and tree statistics, scalars.
    """

    embedding: jax.Array
    node_embeddings: list[jax.Array]
    node_actions: list[jax.Array]
    node_latents: list[jax.Array]
    edge_latents: list[jax.Array]
    diagnostics: dict[str, jax.Array]


def execute_tree(processor_params: Any, node_latents: list[jax.Array], edge_latents: list[jax.Array]) -> jax.Array:
    """d synchronous processor rounds over a tree; returns the root's latent `[H]`.

    Each round, every node of level l < d takes the max over its K children's messages
    (`processor.tree_step`, the dense path); the leaves receive no message, so their update
    aggregates 0, exactly as a padded graph's node without incoming edges.
    """
    depth = len(edge_latents)
    hidden = node_latents[0].shape[-1]
    num_children = edge_latents[0].shape[1]
    for _ in range(depth):
        parents = [
            tree_step(processor_params, node_latents[l], node_latents[l + 1].reshape(-1, num_children, hidden), edge_latents[l])
            for l in range(depth)
        ]
        leaves = leaf_step(processor_params, node_latents[-1])
        node_latents = parents + [leaves]
    chex.assert_shape(node_latents[0], (1, hidden))
    return node_latents[0][0]


@dataclasses.dataclass(frozen=True)
class CNAPAgent:
    """CNAP behind the agent interface (`cnap_jax.agents.networks.Agent`).

    Attributes:
      network: the trainable network.
      processor_params: the frozen pre-trained processor's `{"params": ...}`; not part of
        the trained parameters, so no update can change it.
      transition_coef: weight of the TransE loss.
      transition_hinge: hinge of the negative term.
      transition_sigma: energies are squared distances divided by 2 sigma^2.
      tree_precision: the matmul algorithm (`jax.default_matmul_precision`) of the tree's
        growth and execution, forward and backward; None: the platform's default.
    """

    network: CNAPNetwork
    processor_params: Any
    transition_coef: float
    transition_hinge: float
    transition_sigma: float
    tree_precision: str | None = None

    @property
    def num_bins(self) -> int:
        """N, bins per action dimension (the network's tree's)."""
        return self.network.tree.num_bins

    def init(self, key: jax.Array, observation_size: int, lane: jax.Array | int = 0) -> Params:
        """Parameters that plan with sampler `network.tree.samplers[lane]`."""
        params_key, tree_key = jax.random.split(key)
        params = self.network.init(params_key, jnp.zeros((observation_size,), jnp.float32), tree_key)
        num_lanes = len(self.network.tree.samplers)
        if num_lanes > 1:
            params = {**params, "lanes": {"sampler_choice": jax.nn.one_hot(lane, num_lanes)}}
        return params

    def apply(self, params: Params, obs: jax.Array, key: jax.Array) -> AgentOutput:
        if self.network.planning == "none":
            logits, value = self.network.apply(params, obs, method=CNAPNetwork.read_embedding)
            return AgentOutput(logits=logits, value=value, aux={})
        # The context is read as the dots are traced, so their transposes in the backward pass keep it.
        with jax.default_matmul_precision(self.tree_precision):
            planning_tree = self.network.apply(params, obs, key, method=CNAPNetwork.grow_tree)
            root_latent = None
            if self.network.planning == "executor":
                frozen = jax.lax.stop_gradient(self.processor_params)
                root_latent = execute_tree(frozen, planning_tree.node_latents, planning_tree.edge_latents)
        logits, value = self.network.apply(params, planning_tree.embedding, root_latent, method=CNAPNetwork.read_out)
        return AgentOutput(logits=logits, value=value, aux=planning_tree.diagnostics)

    def auxiliary_loss(
        self, params: Params, obs: jax.Array, bins: jax.Array, next_obs: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """TransE: pull z + T(z, a) onto z(s'), push the embedding of another state away.

        Negatives are the minibatch's own observations, shuffled, so their embeddings are
        the shuffled z(s).
        """
        one_hots = jax.nn.one_hot(bins, self.num_bins, dtype=jnp.float32)
        embed = functools.partial(self.network.apply, params, method=CNAPNetwork.transition_embeddings)
        z, predicted, next_z = jax.vmap(embed)(obs, one_hots, next_obs)
        negative_z = z[jax.random.permutation(key, obs.shape[0])]
        positive = jnp.sum((predicted - next_z) ** 2, axis=-1)
        negative = jnp.sum((negative_z - next_z) ** 2, axis=-1)
        scale = 1.0 / (2.0 * self.transition_sigma**2)
        positive_loss = (scale * positive).mean()
        negative_loss = jax.nn.relu(self.transition_hinge - scale * negative).mean()
        loss = self.transition_coef * (positive_loss + negative_loss)
        return loss, {"loss/transition_pos": positive_loss, "loss/transition_neg": negative_loss}
