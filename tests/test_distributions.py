"""The factorized categorical over action bins: log-probabilities, entropy, mode and samples."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.agents import distributions


def test_factorized_categorical():
    logits = jnp.log(jnp.array([[0.2, 0.8], [0.5, 0.5], [0.1, 0.9]]))
    bins = jnp.array([1, 0, 0])
    assert distributions.log_prob(logits, bins) == pytest.approx(np.log(0.8 * 0.5 * 0.1), rel=1e-5)
    per_dim = [-(0.2 * np.log(0.2) + 0.8 * np.log(0.8)), np.log(2.0), -(0.1 * np.log(0.1) + 0.9 * np.log(0.9))]
    assert distributions.entropy(logits) == pytest.approx(sum(per_dim), rel=1e-5)
    np.testing.assert_array_equal(distributions.mode(logits), [1, 0, 1])
    samples = jax.vmap(distributions.sample, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), 4000), logits)
    np.testing.assert_allclose(samples.mean(axis=0), [0.8, 0.5, 0.9], atol=0.03)
