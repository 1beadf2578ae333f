"""Binning of a continuous Box action space into N evenly spaced values per dimension.

The paper discretizes each action dimension into N values from `low` to `high`
(`linspace`), so the policy is a factorized categorical over D dimensions x N bins.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def bins_to_actions(bins: jax.Array, low: np.ndarray, high: np.ndarray, num_bins: int) -> jax.Array:
    """Maps bin indices to continuous actions.

    Bin `i` of dimension `d` is `linspace(low[d], high[d], num_bins)[i]`.

    Args:
      bins: `[..., D]` integer bin indices in `[0, num_bins)`.
      low: `[D]` lower bounds of the action space.
      high: `[D]` upper bounds of the action space.
      num_bins: N, the number of bins per dimension (>= 2).

    Returns:
      `[..., D]` float32 actions.
    """
    low = jnp.asarray(low, jnp.float32)
    high = jnp.asarray(high, jnp.float32)
    fraction = bins.astype(jnp.float32) / (num_bins - 1)
    return low + fraction * (high - low)
