"""Checks shared by the env tests: a tiny jitted env, and its bookkeeping against a numpy tally."""

import jax
import numpy as np

from cnap_jax import envs


def tiny_jitted_env(name: str):
    """Two envs with a 3-step limit, and their jitted reset and step."""
    env = envs.make_env(name, num_envs=2, episode_length=3)
    return env, jax.jit(env.reset), jax.jit(env.step)


def run_and_check_bookkeeping(env, reset, step) -> None:
    """Steps a jitted env past two tiny time limits, checking each step against a numpy tally.

    Checks finiteness, truncation at the limit (and never together with termination), the
    returns and lengths of completed episodes, fresh random auto-resets, action clipping
    (random actions reach 1.5x past the box) and that jit compiles reset and step once.
    """
    num_envs, episode_length = env.num_envs, env.episode_length
    state = reset(jax.random.PRNGKey(0))
    initial_obs = np.asarray(state.obs)
    assert np.all(np.isfinite(initial_obs))
    assert not np.array_equal(initial_obs[0], initial_obs[1]), "each env needs its own reset"
    assert np.all(np.asarray(state.reward) == 0) and not np.any(state.terminated | state.truncated)

    rng = np.random.default_rng(0)
    low, high = env.action_spec.low, env.action_spec.high
    middle, half_width = (low + high) / 2, (high - low) / 2
    tally_return = np.zeros(num_envs, np.float32)
    tally_length = np.zeros(num_envs, np.int32)
    for _ in range(2 * episode_length + 1):
        action = middle + half_width * rng.uniform(-1.5, 1.5, (num_envs, env.action_spec.dim))
        state = step(state, action.astype(np.float32))
        obs, final_obs = np.asarray(state.obs), np.asarray(state.final_obs)
        reward = np.asarray(state.reward)
        terminated, truncated = np.asarray(state.terminated), np.asarray(state.truncated)
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(final_obs))
        assert np.all(np.isfinite(reward))

        tally_return += reward
        tally_length += 1
        done = terminated | truncated
        assert not np.any(terminated & truncated)
        np.testing.assert_array_equal(truncated, (tally_length == episode_length) & ~terminated)
        np.testing.assert_allclose(state.completed_return, np.where(done, tally_return, 0), atol=1e-5)
        np.testing.assert_array_equal(state.completed_length, np.where(done, tally_length, 0))
        tally_return[done], tally_length[done] = 0, 0
        np.testing.assert_allclose(state.episode_return, tally_return, atol=1e-5)
        np.testing.assert_array_equal(state.episode_step, tally_length)
        np.testing.assert_array_equal(obs[~done], final_obs[~done])
        for i in np.flatnonzero(done):
            assert not np.array_equal(obs[i], final_obs[i])
            assert not np.array_equal(obs[i], initial_obs[i]), "auto-reset must draw a fresh state"
    reset(jax.random.PRNGKey(1))
    assert reset._cache_size() == 1
    assert step._cache_size() == 1
