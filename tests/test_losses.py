"""GAE with time-limit bootstrapping and the clipped PPO loss, by hand and against a Python loop."""

import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.training.losses import compute_gae, ppo_loss


def test_gae_hand_computed_with_truncation_and_termination():
    # Step 0 continues, step 1 is cut by the time limit (bootstraps from V(final obs) = 4),
    # step 2 terminates (no bootstrap). gamma = lambda = 0.5.
    advantages, targets = compute_gae(
        rewards=jnp.array([[1.0], [2.0], [3.0]]),
        values=jnp.array([[0.5], [1.0], [1.5]]),
        next_values=jnp.array([[1.0], [4.0], [2.0]]),
        terminated=jnp.array([[False], [False], [True]]),
        done=jnp.array([[False], [True], [True]]),
        gamma=0.5,
        gae_lambda=0.5,
    )
    # deltas: 1 + .5*1 - .5 = 1; 2 + .5*4 - 1 = 3; 3 - 1.5 = 1.5.
    np.testing.assert_allclose(advantages[:, 0], [1.0 + 0.25 * 3.0, 3.0, 1.5])
    np.testing.assert_allclose(targets[:, 0], [2.25, 4.0, 3.0])


def python_gae(rewards, values, next_values, terminated, done, gamma, lam):
    steps, envs = rewards.shape
    advantages = np.zeros_like(rewards)
    for b in range(envs):
        running = 0.0
        for t in reversed(range(steps)):
            bootstrap = 0.0 if terminated[t, b] else next_values[t, b]
            delta = rewards[t, b] + gamma * bootstrap - values[t, b]
            running = delta + (0.0 if done[t, b] else gamma * lam * running)
            advantages[t, b] = running
    return advantages


def test_gae_matches_python_loop():
    rng = np.random.default_rng(0)
    shape = (17, 5)
    rewards, values, next_values = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
    done = rng.random(shape) < 0.2
    terminated = done & (rng.random(shape) < 0.5)
    advantages, targets = compute_gae(rewards, values, next_values, terminated, done, 0.99, 0.95)
    expected = python_gae(rewards, values, next_values, terminated, done, 0.99, 0.95)
    np.testing.assert_allclose(advantages, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(targets, expected + values, rtol=1e-5, atol=1e-5)


def test_ppo_loss_hand_computed():
    terms = ppo_loss(
        log_probs=jnp.log(jnp.array([1.5, 0.5])),
        old_log_probs=jnp.zeros(2),
        advantages=jnp.array([1.0, -1.0]),
        values=jnp.array([1.0, 0.0]),
        old_values=jnp.array([0.5, 0.5]),
        targets=jnp.array([2.0, 0.0]),
        entropies=jnp.array([1.0, 2.0]),
        clip_eps=0.2,
        value_coef=0.5,
        entropy_coef=0.01,
        clip_value_loss=True,
    )
    # Surrogates: min(1.5, 1.2) = 1.2 and min(-0.5, -0.8) = -0.8.
    assert terms.policy == pytest.approx(-0.2)
    # Clipped values 0.7 and 0.3: max(1, 1.69) and max(0, 0.09).
    assert terms.value == pytest.approx(0.5 * (1.69 + 0.09) / 2)
    assert terms.entropy == pytest.approx(1.5)
    assert terms.total == pytest.approx(-0.2 + 0.5 * 0.445 - 0.01 * 1.5, abs=1e-6)
    assert terms.clip_fraction == pytest.approx(1.0)
    expected_kl = ((0.5 - np.log(1.5)) + (-0.5 - np.log(0.5))) / 2
    assert terms.approx_kl == pytest.approx(expected_kl, rel=1e-5)


def test_ppo_loss_unclipped_value():
    terms = ppo_loss(
        log_probs=jnp.zeros(1), old_log_probs=jnp.zeros(1), advantages=jnp.ones(1),
        values=jnp.array([1.0]), old_values=jnp.array([0.5]), targets=jnp.array([2.0]),
        entropies=jnp.zeros(1), clip_eps=0.2, value_coef=1.0, entropy_coef=0.0, clip_value_loss=False,
    )
    assert terms.value == pytest.approx(0.5)
    assert terms.policy == pytest.approx(-1.0)
