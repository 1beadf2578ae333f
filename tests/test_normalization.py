"""Running observation statistics and the reward scaler."""

import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.training.normalization import RewardScaler, RunningMeanStd


def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)).astype(np.float32) for n in (5, 17, 1, 40)]
    stats = RunningMeanStd.create((4,))
    for batch in batches:
        stats = stats.update(jnp.asarray(batch))
    data = np.concatenate(batches)
    np.testing.assert_allclose(stats.mean, data.mean(axis=0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(stats.var, data.var(axis=0), rtol=1e-3)
    normalized = stats.normalize(jnp.asarray(data), clip=10.0)
    np.testing.assert_allclose(normalized.mean(axis=0), 0.0, atol=1e-3)
    np.testing.assert_allclose(normalized.std(axis=0), 1.0, atol=1e-3)
    assert float(stats.normalize(jnp.full((4,), 1e6), clip=5.0).max()) == pytest.approx(5.0)


def test_reward_scaler_tracks_discounted_return_and_resets_on_done():
    scaler = RewardScaler.create(2)
    scaler, scaled = scaler.update_and_scale(jnp.array([1.0, 2.0]), jnp.array([False, True]), 0.5, 10.0)
    np.testing.assert_allclose(scaler.discounted_return, [1.0, 0.0])
    np.testing.assert_allclose(scaled, np.array([1.0, 2.0]) / np.sqrt(scaler.return_stats.var + 1e-8), rtol=1e-5)
    scaler, _ = scaler.update_and_scale(jnp.array([1.0, 1.0]), jnp.array([False, False]), 0.5, 10.0)
    np.testing.assert_allclose(scaler.discounted_return, [1.5, 1.0])
