"""Bins to actions: evenly spaced over each dimension's bounds."""

import jax.numpy as jnp
import numpy as np

from cnap_jax.agents.discretization import bins_to_actions


def test_bins_are_linspace_per_dimension():
    low = np.array([-1.0, 0.0, -0.4], np.float32)
    high = np.array([1.0, 2.0, 0.4], np.float32)
    num_bins = 11
    all_bins = jnp.tile(jnp.arange(num_bins)[:, None], (1, 3))
    actions = bins_to_actions(all_bins, low, high, num_bins)
    expected = np.stack([np.linspace(l, h, num_bins) for l, h in zip(low, high)], axis=1)
    np.testing.assert_allclose(actions, expected, rtol=1e-6, atol=1e-7)
    assert actions.dtype == jnp.float32
    np.testing.assert_allclose(actions[0], low)
    np.testing.assert_allclose(actions[-1], high)


def test_two_bins_are_the_bounds():
    actions = bins_to_actions(jnp.array([[0], [1]]), np.array([-2.0]), np.array([3.0]), 2)
    np.testing.assert_allclose(actions[:, 0], [-2.0, 3.0])
