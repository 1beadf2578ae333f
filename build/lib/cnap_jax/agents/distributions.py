"""Factorized categorical over D action dimensions x N bins (Tang & Agrawal, 2020).

The joint probability of an action vector is the product of D independent categoricals,
so log-probabilities and entropies are sums over dimensions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def log_prob(logits: jax.Array, bins: jax.Array) -> jax.Array:
    """Log-probability `[]` of bins `[D]` (int) under logits `[D, N]`."""
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    return jnp.take_along_axis(log_probs, bins[:, None], axis=-1).sum()


def entropy(logits: jax.Array) -> jax.Array:
    """Entropy `[]` of the joint distribution: the sum of the D per-dimension entropies."""
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    return -(jnp.exp(log_probs) * log_probs).sum()


def sample(key: jax.Array, logits: jax.Array) -> jax.Array:
    """Samples bins `[D]` (int32) from logits `[D, N]`."""
    return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


def mode(logits: jax.Array) -> jax.Array:
    """Most likely bins `[D]` (int32) under logits `[D, N]`."""
    return jnp.argmax(logits, axis=-1).astype(jnp.int32)
