"""The MuJoCo environments on MJX: gymnasium's Swimmer-v5, and brax's envs on its mjx backend."""

from __future__ import annotations

import contextlib
import functools
import io
import pathlib
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cnap_jax.envs.core import Box, EnvCore

# MJX prints "Failed to import warp" on import when the optional Warp GPU backend, which this
# package does not use, is not installed.
with contextlib.redirect_stdout(io.StringIO()):
    from brax import envs as brax_envs
    from mujoco import mjx

_ASSETS = pathlib.Path(__file__).parents[1] / "assets"


def _warn_from_mujoco(message: str) -> None:
    """Raises a MuJoCo warning as a Python `RuntimeWarning`."""
    warnings.warn(f"MuJoCo: {message.strip()}", RuntimeWarning, stacklevel=2)


# MuJoCo's default warning handler appends to MUJOCO_LOG.TXT in the current working directory
# (brax's half_cheetah.xml alone triggers a deprecation warning on every load), littering run
# folders; Python warnings can be filtered and logged like any other. A handler somebody else
# installed first is left in place.
if mujoco.get_mju_user_warning() is None:
    mujoco.set_mju_user_warning(_warn_from_mujoco)



def swimmer_core() -> EnvCore:
    """gymnasium's Swimmer-v5 with default arguments, on MJX.

    inner is the `mjx.Data` of one swimmer. Observation [8]: qpos[2:] ++ qvel (the planar
    position of the torso is left out). Reward: x-velocity of the torso minus 1e-4 * |action|^2.
    The swimmer never terminates.
    """
    mj_model = mujoco.MjModel.from_xml_path(str(_ASSETS / "swimmer.xml"))
    model = mjx.put_model(mj_model)
    frame_skip = 4
    dt = mj_model.opt.timestep * frame_skip
    reset_noise_scale = 0.1
    forward_reward_weight, ctrl_cost_weight = 1.0, 1e-4

    def observe(data: mjx.Data) -> jax.Array:
        return jnp.concatenate([data.qpos[2:], data.qvel])

    def reset(key: jax.Array) -> tuple[mjx.Data, jax.Array]:
        qpos_key, qvel_key = jax.random.split(key)
        noise = functools.partial(
            jax.random.uniform, minval=-reset_noise_scale, maxval=reset_noise_scale
        )
        qpos = mj_model.qpos0.astype(np.float32) + noise(qpos_key, (mj_model.nq,))
        qvel = noise(qvel_key, (mj_model.nv,))  # gymnasium's init_qvel is zero
        data = mjx.forward(model, mjx.make_data(model).replace(qpos=qpos, qvel=qvel))
        return data, observe(data)

    def step(data: mjx.Data, action: jax.Array):
        x_before = data.qpos[0]
        data = data.replace(ctrl=action)
        # A scan, not a Python loop, so the RK4 step is traced and compiled once, not 4 times.
        data, _ = jax.lax.scan(lambda d, _: (mjx.step(model, d), None), data, length=frame_skip)
        x_velocity = (data.qpos[0] - x_before) / dt
        reward = forward_reward_weight * x_velocity - ctrl_cost_weight * jnp.sum(action**2)
        return data, observe(data), reward, jnp.zeros((), bool)

    ctrl_range = mj_model.actuator_ctrlrange
    return EnvCore(reset, step, Box(ctrl_range[:, 0], ctrl_range[:, 1]), default_episode_length=1000)


# brax's humanoid.py sets these MJX solver options for its humanoid: Newton with 1 iteration and
# 4 line-search steps instead of the model file's 8 and 50. brax's HumanoidStandup loads the same
# body but keeps the file's options; with these it steps about 2.5x faster on GPU (6.5x on a
# 2-core CPU with 64 envs).
FAST_HUMANOID_SOLVER = {
    "opt.solver": mujoco.mjtSolver.mjSOL_NEWTON,
    "opt.disableflags": mujoco.mjtDisableBit.mjDSBL_EULERDAMP,
    "opt.iterations": 1,
    "opt.ls_iterations": 4,
}


def brax_core(brax_name: str, solver_options: dict[str, Any] | None = None) -> EnvCore:
    """A raw brax env (no brax wrappers) on the mjx backend.

    inner is brax's `State`; its `done` is termination (brax leaves time limits to wrappers).

    Args:
        brax_name: name in `brax.envs`.
        solver_options: `System.tree_replace` overrides applied after loading, if any.
    """
    with warnings.catch_warnings():
        # brax warns on every load that it is unmaintained; cnap_jax only uses its env
        # definitions, on MJX, which is maintained.
        warnings.filterwarnings("ignore", message="Brax System, piplines", category=UserWarning)
        # brax's half_cheetah.xml sets the deprecated `settotalmass`, which the user cannot change.
        warnings.filterwarnings("ignore", message="MuJoCo: compiler attribute 'settotalmass' is deprecated", category=RuntimeWarning)
        env = brax_envs.get_environment(brax_name, backend="mjx")  # brax defaults to generalized
    if solver_options:
        env.sys = env.sys.tree_replace(solver_options)
    ctrl_range = np.asarray(env.sys.actuator.ctrl_range, np.float32)
    action_spec = Box(ctrl_range[:, 0], ctrl_range[:, 1])

    def reset(key: jax.Array):
        state = env.reset(key)
        return state, state.obs

    def step(state, action: jax.Array):
        # Agents act in actuator units (as in gymnasium); brax's envs take [-1, 1] and map it
        # back onto the actuator range themselves.
        unit_action = 2.0 * (action - action_spec.low) / (action_spec.high - action_spec.low) - 1.0
        state = env.step(state, unit_action)
        return state, state.obs, state.reward, state.done > 0.5

    return EnvCore(reset, step, action_spec, default_episode_length=1000)


def humanoidstandup_core() -> EnvCore:
    """brax's HumanoidStandup with `FAST_HUMANOID_SOLVER`, the solver brax's humanoid uses."""
    return brax_core("humanoidstandup", FAST_HUMANOID_SOLVER)
