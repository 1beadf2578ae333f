"""Neighbour samplers: which K actions each node of the planning tree expands.

Every sampler is a pure function with one signature,

    sampler(key, inputs, num_neighbours, action_dim, num_bins) -> one_hots [K, D, N]

where `inputs` holds the distribution parameters that the agent's network computed for the
node (`{}` for the parameter-free samplers, `mean`/`std` `[D]` for `learned_gaussian`,
`logits` `[D, N]` for the categorical ones). The one-hots are exactly one-hot in the forward
pass; for the learned samplers they carry straight-through gradients to their inputs.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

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


SAMPLERS: dict[str, Sampler] = {
    "expand_all": expand_all,
    "manual_gaussian": manual_gaussian,
    "learned_gaussian": learned_gaussian,
    "reuse_policy": gumbel_categorical,
    "learned_sampling": gumbel_categorical,
    "uniform": uniform,
}
