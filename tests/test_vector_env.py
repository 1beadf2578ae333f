"""`VectorEnv`'s bookkeeping (time limits, returns, auto-resets, action clipping) and its resets drawn in advance, on MountainCar.

The MuJoCo envs' bookkeeping is checked in test_mujoco_envs.py, beside their physics.
"""

import jax
import jax.numpy as jnp
import numpy as np

from cnap_jax import envs
from env_checks import run_and_check_bookkeeping, tiny_jitted_env


def test_mountaincar_jitted_bookkeeping():
    run_and_check_bookkeeping(*tiny_jitted_env("mountaincar"))


def test_finished_envs_restart_from_the_states_drawn_in_advance():
    env = envs.make_env("mountaincar", num_envs=3, episode_length=2)
    step, refresh = jax.jit(env.step), jax.jit(env.refresh_resets)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert not np.array_equal(state.obs, state.next_obs), "the first restart differs from the first start"
    actions = jnp.zeros((3, 1))
    state = step(step(state, actions), actions)
    assert state.truncated.all()
    np.testing.assert_array_equal(state.obs, state.next_obs)
    refreshed = refresh(state)
    np.testing.assert_array_equal(refreshed.obs, state.obs)
    assert not np.array_equal(refreshed.next_obs, state.next_obs)
    assert len(np.unique(np.asarray(refreshed.next_obs[:, 0]))) == 3, "each env draws its own"
