"""Neighbour samplers: which K actions each node of the planning tree expands, and their registry.

Every sampler draws with a pure function of one signature,

    draw(key, inputs, num_neighbours, action_dim, num_bins) -> one_hots [K, D, N]

where `inputs` holds the distribution parameters that the agent's network computed for the
node (`{}` for the parameter-free samplers, `mean`/`std` `[D]` for `learned_gaussian`,
`logits` `[D, N]` for the categorical ones). The one-hots are exactly one-hot in the forward
pass; for the learned samplers they carry straight-through gradients to their inputs.

`SAMPLERS` is the one registry of samplers: each entry (`SamplerSpec`) says how it draws,
how many actions it expands, which layers of its own `CNAPNetwork` trains for it and what
it reads from them. The config, the network and the training command's help all read it.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cnap_jax.config import AgentConfig

Sampler = Callable[[jax.Array, dict, int, int, int], jax.Array]


def _hard_one_hots(bins: jax.Array, num_bins: int) -> jax.Array:
    return jax.nn.one_hot(bins, num_bins, dtype=jnp.float32)


def uniform(key: jax.Array, inputs: dict, num_neighbours: int, action_dim: int, num_bins: int) -> jax.Array:
    """Each dimension's bin uniformly at random."""
    del inputs
    bins = jax.random.randint(key, (num_neighbours, action_dim), 0, num_bins)
    return _hard_one_hots(bins, num_bins)


def manual_gaussian(key: jax.Array, inputs: dict, num_neighbours: int, action_dim: int, num_bins: int) -> jax.Array:
    """The paper's Manual-Gaussian: per dimension N(N/2, N/4), rounded and clipped to [0, N-1]."""
    del inputs
    draws = num_bins / 2 + num_bins / 4 * jax.random.normal(key, (num_neighbours, action_dim))
    bins = jnp.clip(jnp.round(draws), 0, num_bins - 1).astype(jnp.int32)
    return _hard_one_hots(bins, num_bins)


def learned_gaussian(key: jax.Array, inputs: dict, num_neighbours: int, action_dim: int, num_bins: int) -> jax.Array:
    """Learned-Gaussian: reparameterized N(mean, std) per dimension, rounded to a bin.

    The forward pass is the one-hot of the rounded, clipped draw; the backward pass goes
    through a triangular interpolation of the draw between its two nearest bins, so the
    gradient reaches `mean` and `std` (the authors' code gives this sampler none).
    """
    mean, std = inputs["mean"], inputs["std"]
    noise = jax.random.normal(key, (num_neighbours, action_dim))
    draws = jnp.clip(mean + std * noise, 0.0, num_bins - 1.0)
    hard = _hard_one_hots(jnp.round(draws).astype(jnp.int32), num_bins)
    soft = jax.nn.relu(1.0 - jnp.abs(jnp.arange(num_bins) - draws[..., None]))
    return hard + (soft - jax.lax.stop_gradient(soft))  # exactly `hard` in the forward pass


def gumbel_categorical(key: jax.Array, inputs: dict, num_neighbours: int, action_dim: int, num_bins: int) -> jax.Array:
    """K draws from the factorized categorical `logits` `[D, N]`, Gumbel-softmax straight-through.

    Serves `learned_sampling` (a separate linear layer's logits) and `reuse_policy` (the
    policy head's logits on [z, 0]); `inputs["temperature"]` is the softmax temperature.
    """
    logits = inputs["logits"]
    gumbel = jax.random.gumbel(key, (num_neighbours, action_dim, num_bins))
    soft = jax.nn.softmax((logits + gumbel) / inputs["temperature"], axis=-1)
    hard = _hard_one_hots(jnp.argmax(logits + gumbel, axis=-1), num_bins)
    return hard + (soft - jax.lax.stop_gradient(soft))  # exactly `hard` in the forward pass


def all_actions(action_dim: int, num_bins: int) -> np.ndarray:
    """Every one of the N^D bin vectors, `[N^D, D]` int32, in lexicographic order."""
    return np.array(list(itertools.product(range(num_bins), repeat=action_dim)), np.int32).reshape(-1, action_dim)


def expand_all(key: jax.Array, inputs: dict, num_neighbours: int, action_dim: int, num_bins: int) -> jax.Array:
    """All N^D actions (XLVIN's full expansion); `num_neighbours` must be N^D."""
    del key, inputs
    bins = all_actions(action_dim, num_bins)
    if bins.shape[0] != num_neighbours:
        raise ValueError(f"expand_all expands N^D = {bins.shape[0]} actions, not {num_neighbours}.")
    return _hard_one_hots(jnp.asarray(bins), num_bins)


def no_layers(action_dim: int, num_bins: int) -> dict[str, nn.Module]:
    """A sampler without trainable layers of its own."""
    del action_dim, num_bins
    return {}


def no_inputs(network: Any, z: jax.Array) -> dict[str, jax.Array]:
    """A sampler that reads nothing from the network."""
    del network, z
    return {}


def gaussian_layers(action_dim: int, num_bins: int) -> dict[str, nn.Module]:
    """Learned-Gaussian's mean and spread heads, `[D]` each."""
    del num_bins
    return {"sampler_mean": nn.Dense(action_dim), "sampler_std": nn.Dense(action_dim)}


def gaussian_inputs(network: Any, z: jax.Array) -> dict[str, jax.Array]:
    """`mean`, `std` `[P, D]` in bin units, from `gaussian_layers` on the embeddings `[P, k]`."""
    bins = network.tree.num_bins
    # Centred on the middle bin with a spread of N/4 at initialization, as Manual-Gaussian.
    mean = (bins - 1) / 2 * (1.0 + jnp.tanh(network.sampler_mean(z)))
    std = bins / 4 * jax.nn.softplus(network.sampler_std(z) + 0.5413) + 1e-3
    return {"mean": mean, "std": std}


def logits_layers(action_dim: int, num_bins: int) -> dict[str, nn.Module]:
    """Learned sampling's linear layer, `D * N` logits."""
    return {"sampler_logits": nn.Dense(action_dim * num_bins)}


def logits_inputs(network: Any, z: jax.Array) -> dict[str, jax.Array]:
    """`logits` `[P, D, N]` of `logits_layers` on the embeddings `[P, k]`, and the Gumbel `temperature` `[P]`."""
    tree = network.tree
    logits = network.sampler_logits(z).reshape(z.shape[0], tree.action_dim, tree.num_bins)
    return {"logits": logits, "temperature": jnp.full((z.shape[0],), tree.gumbel_temperature)}


def policy_inputs(network: Any, z: jax.Array) -> dict[str, jax.Array]:
    """`logits` `[P, D, N]` of the policy head on [z, 0] for embeddings `[P, k]`, and the Gumbel `temperature` `[P]`."""
    # The policy head with the executor's output zeroed, as the paper does.
    logits, _ = network.heads(jnp.concatenate([z, jnp.zeros_like(z)], axis=-1))
    return {"logits": logits, "temperature": jnp.full((z.shape[0],), network.tree.gumbel_temperature)}


@dataclasses.dataclass(frozen=True)
class SamplerSpec:
    """One neighbour sampler: how it draws, how many actions it expands, its layers and what it reads."""

    draw: Sampler
    """The pure draw function, `(key, inputs, K, D, N) -> one-hots [K, D, N]`."""
    summary: str
    """What it draws, in a few words, for the training command's help."""
    expands_every_action: bool = False
    """K is N^D, every action, whatever `num_neighbours` is; it cannot train as a lane beside samplers of K actions."""
    layers: Callable[[int, int], dict[str, nn.Module]] = no_layers
    """`(D, N) -> {name: layer}`, its own trainable layers in `CNAPNetwork`; the names are parameter names, which checkpoints keep."""
    inputs: Callable[[Any, jax.Array], dict[str, jax.Array]] = no_inputs
    """`(network, z [P, k]) -> inputs` with a leading `[P]` axis: what `draw` reads at P nodes, from the bound `CNAPNetwork`."""

    def tree_width(self, num_neighbours: int, action_dim: int, num_bins: int) -> int:
        """K, the actions it expands per node: N^D or `num_neighbours`."""
        return num_bins**action_dim if self.expands_every_action else num_neighbours


SAMPLERS: dict[str, SamplerSpec] = {
    "expand_all": SamplerSpec(expand_all, "every one of the N^D actions, as XLVIN", expands_every_action=True),
    "manual_gaussian": SamplerSpec(manual_gaussian, "N(N/2, N/4) per dimension, the paper's Manual-Gaussian"),
    "learned_gaussian": SamplerSpec(
        learned_gaussian, "a learned Gaussian per dimension", layers=gaussian_layers, inputs=gaussian_inputs
    ),
    "reuse_policy": SamplerSpec(gumbel_categorical, "Gumbel draws from the policy head on [z, 0]", inputs=policy_inputs),
    "learned_sampling": SamplerSpec(
        gumbel_categorical, "Gumbel draws from a learned layer's logits", layers=logits_layers, inputs=logits_inputs
    ),
    "uniform": SamplerSpec(uniform, "uniformly random bins"),
}
"""Every neighbour sampler by name, in the order the help and error messages list them."""


def tree_width(agent: AgentConfig, action_dim: int) -> int:
    """K of `agent`'s tree: N^D for a sampler that expands every action (expand_all), else `num_neighbours`; sampler lanes share it."""
    return SAMPLERS[agent.samplers[0]].tree_width(agent.num_neighbours, action_dim, agent.num_bins)
