"""The samplers: each draws K valid one-hots; manual-Gaussian's and expand-all's draws (the registry's agreement with config and CLI: test_registry.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.agents import samplers


@pytest.mark.parametrize("sampler", ["manual_gaussian", "learned_gaussian", "reuse_policy", "learned_sampling", "uniform"])
def test_samplers_give_k_valid_one_hots(sampler):
    inputs = {
        "learned_gaussian": {"mean": jnp.array([1.0, 3.0]), "std": jnp.array([0.5, 2.0])},
        "reuse_policy": {"logits": jnp.zeros((2, 5)), "temperature": 1.0},
        "learned_sampling": {"logits": jnp.zeros((2, 5)), "temperature": 1.0},
    }.get(sampler, {})
    one_hots = samplers.SAMPLERS[sampler].draw(jax.random.PRNGKey(0), inputs, 7, 2, 5)
    assert one_hots.shape == (7, 2, 5)
    np.testing.assert_allclose(one_hots.sum(-1), 1.0, atol=1e-6)
    assert set(np.unique(np.asarray(one_hots))) <= {0.0, 1.0}


def test_manual_gaussian_is_centred_and_clipped():
    one_hots = samplers.manual_gaussian(jax.random.PRNGKey(0), {}, 20000, 1, 11)
    bins = np.asarray(one_hots.argmax(-1))[:, 0]
    assert bins.min() == 0 and bins.max() == 10
    draws = np.clip(np.round(5.5 + 2.75 * np.random.default_rng(0).normal(size=200000)), 0, 10)
    assert abs(bins.mean() - draws.mean()) < 0.05


def test_expand_all_enumerates_every_action_once():
    one_hots = samplers.expand_all(jax.random.PRNGKey(0), {}, 27, 3, 3)
    bins = np.asarray(one_hots.argmax(-1))
    assert bins.shape == (27, 3)
    assert len({tuple(row) for row in bins}) == 27
    with pytest.raises(ValueError, match="27"):
        samplers.expand_all(jax.random.PRNGKey(0), {}, 10, 3, 3)
