"""Checks shared by the env tests: each env's sizes and state types, a tiny jitted env and its bookkeeping against a numpy tally."""

import jax
import jax.numpy as jnp
import numpy as np

from cnap_jax import envs

# name: (observation size, action dimension)
EXPECTED_SIZES = {
    "mountaincar": (2, 1),
    "swimmer": (8, 2),
    "halfcheetah": (17, 6),
    "humanoid": (244, 17),
    "humanoidstandup": (244, 17),
    "ant": (27, 8),
    "hopper": (11, 3),
    "walker2d": (17, 6),
}


def _leaf_types(tree):
    """Tree structure and (shape, dtype, weak_type) of every leaf: what jit's cache is keyed on."""
    return jax.tree.structure(tree), [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(tree)]


def check_sizes_and_types(env, state, next_state) -> None:
    """The env's sizes and action box, and the shapes and dtypes of a state `[B, ...]` and the next
    (arrays or their shapes); the same types before and after a step, so that jit compiles step once."""
    num_envs = env.num_envs
    observation_size, action_dim = EXPECTED_SIZES[env.name]
    assert env.observation_size == observation_size
    assert env.action_spec.dim == action_dim
    assert env.action_spec.low.dtype == env.action_spec.high.dtype == np.float32
    assert np.all(env.action_spec.low < env.action_spec.high)
    hash(env)  # usable as a static argument
    for field, (shape, dtype) in {
        "obs": ((num_envs, observation_size), jnp.float32),
        "final_obs": ((num_envs, observation_size), jnp.float32),
        "reward": ((num_envs,), jnp.float32),
        "terminated": ((num_envs,), jnp.bool_),
        "truncated": ((num_envs,), jnp.bool_),
        "episode_step": ((num_envs,), jnp.int32),
        "episode_return": ((num_envs,), jnp.float32),
        "completed_return": ((num_envs,), jnp.float32),
        "completed_length": ((num_envs,), jnp.int32),
        "key": ((num_envs, 2), jnp.uint32),
    }.items():
        leaf = getattr(next_state, field)
        assert (leaf.shape, leaf.dtype) == (shape, dtype), field
    for leaf in jax.tree.leaves(next_state.inner):
        assert leaf.shape[0] == num_envs
        assert leaf.dtype != jnp.float64
    # Same structure, shapes, dtypes and weak types before and after a step: jit compiles
    # step once and feeds its output back in without compiling again.
    assert _leaf_types(next_state) == _leaf_types(state)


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
