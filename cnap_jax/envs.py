"""One registry of batched, auto-resetting, episode-limited JAX environments.

Each environment is written once as an unbatched functional core, `_Core`, with
`reset(key) -> (inner, obs)` and `step(inner, action) -> (inner, obs, reward, terminated)`
and no notion of time. `VectorEnv` is the one generic wrapper around a core: it vmaps it over
`num_envs` copies, applies the time limit, keeps truncation apart from termination, tracks
episode returns and lengths, and restarts every finished env from a random initial state drawn
in advance (`refresh_resets` draws new ones; the trainer does so once per rollout). All of it
is pure and jittable, so whole rollouts run inside `jax.lax.scan` on the accelerator.

Environments (`ENV_NAMES`):
  mountaincar: gymnasium's MountainCarContinuous-v0, in plain JAX.
  swimmer: gymnasium's Swimmer-v5 on MuJoCo MJX (brax's swimmer refuses the mjx backend).
  halfcheetah, humanoid, humanoidstandup, ant, hopper, walker2d: brax's envs, mjx backend.

Typical use:
  env = make_env("hopper", num_envs=2048)
  state = jax.jit(env.reset)(jax.random.key(0))
  state = jax.jit(env.step)(state, actions)  # actions: [2048, env.action_spec.dim]
  state = jax.jit(env.refresh_resets)(state)  # now and then: new initial states for auto-resets
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import pathlib
import warnings
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# MJX prints "Failed to import warp" on import when the optional Warp GPU backend, which this
# package does not use, is not installed.
with contextlib.redirect_stdout(io.StringIO()):
    from brax import envs as brax_envs
    from mujoco import mjx

_ASSETS = pathlib.Path(__file__).parent / "assets"


def _warn_from_mujoco(message: str) -> None:
    """Raises a MuJoCo warning as a Python `RuntimeWarning`."""
    warnings.warn(f"MuJoCo: {message.strip()}", RuntimeWarning, stacklevel=2)


# MuJoCo's default warning handler appends to MUJOCO_LOG.TXT in the current working directory
# (brax's half_cheetah.xml alone triggers a deprecation warning on every load), littering run
# folders; Python warnings can be filtered and logged like any other. A handler somebody else
# installed first is left in place.
if mujoco.get_mju_user_warning() is None:
    mujoco.set_mju_user_warning(_warn_from_mujoco)


@dataclasses.dataclass(frozen=True, eq=False)
class Box:
    """Continuous action space: the box [low, high] in R^D.

    Attributes:
        low: [D] float32, lower bound of each action dimension (read-only).
        high: [D] float32, upper bound of each action dimension (read-only).
    """

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self):
        # Frozen fields holding writeable arrays could still change under a jit cache keyed on
        # them; read-only float32 copies make equality and hashing by value sound.
        for field in ("low", "high"):
            bound = np.array(getattr(self, field), dtype=np.float32).reshape(-1)
            bound.setflags(write=False)
            object.__setattr__(self, field, bound)
        if self.low.shape != self.high.shape or np.any(self.low > self.high):
            raise ValueError(f"Box needs low <= high of one shape, got {self.low} and {self.high}.")

    @property
    def dim(self) -> int:
        """D, the number of action dimensions."""
        return self.low.shape[0]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Box):
            return NotImplemented
        return np.array_equal(self.low, other.low) and np.array_equal(self.high, other.high)

    def __hash__(self) -> int:
        return hash((self.low.tobytes(), self.high.tobytes()))


@flax.struct.dataclass
class EnvState:
    """State of B environments stepped in lockstep; every field has leading axis [B].

    Attributes:
        inner: env-specific pytree (physics state).
        obs: [B, O] float32, observation the agent acts on next (after auto-reset).
        reward: [B] float32, reward of the last step (0 right after reset).
        terminated: [B] bool, the last step reached a terminal state.
        truncated: [B] bool, the last step hit the time limit and did NOT terminate.
        final_obs: [B, O] float32, observation reached by the last step, before any auto-reset
            (equal to `obs` where the episode goes on). Bootstrap truncated episodes from it.
        episode_step: [B] int32, steps taken in the current episode.
        episode_return: [B] float32, undiscounted return so far in the current episode.
        completed_return: [B] float32, return of the episode that ended at this step (0 where
            none ended).
        completed_length: [B] int32, length of the episode that ended at this step (0 where
            none ended).
        next_inner: env-specific pytree, the state an env restarts from when its episode ends.
        next_obs: [B, O] float32, the observation of `next_inner`.
        key: [B, 2] uint32, raw PRNG key of each env, split whenever its `next_inner` is drawn.
    """

    inner: Any
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    episode_step: jax.Array
    episode_return: jax.Array
    completed_return: jax.Array
    completed_length: jax.Array
    next_inner: Any
    next_obs: jax.Array
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class _Core:
    """One unbatched environment without time limit: pure functions of one env's state.

    Attributes:
        reset: key [2] uint32 -> (inner, obs [O] float32), a random initial state.
        step: (inner, action [D] float32 within `action_spec`) ->
            (inner, obs [O], reward [] float32, terminated [] bool).
        action_spec: the actions `step` accepts.
        default_episode_length: the time limit of the reference implementation.
        clips_actions: `step` accepts any action and clips only what the physics needs, as its
            reference does (MountainCar charges gymnasium's cost on the raw action); else
            `VectorEnv` clips actions to `action_spec` first.
    """

    reset: Callable[[jax.Array], tuple[Any, jax.Array]]
    step: Callable[[Any, jax.Array], tuple[Any, jax.Array, jax.Array, jax.Array]]
    action_spec: Box
    default_episode_length: int
    clips_actions: bool = False


def _mountaincar_core() -> _Core:
    """gymnasium's MountainCarContinuous-v0 (continuous_mountain_car.py), step for step.

    inner is [2] float32 (position, velocity), which is also the observation.
    """
    min_position, max_position = -1.2, 0.6
    max_speed = 0.07
    goal_position, goal_velocity = 0.45, 0.0
    power = 0.0015

    def reset(key: jax.Array) -> tuple[jax.Array, jax.Array]:
        position = jax.random.uniform(key, (), jnp.float32, minval=-0.6, maxval=-0.4)
        inner = jnp.stack([position, jnp.zeros((), jnp.float32)])
        return inner, inner

    def step(inner: jax.Array, action: jax.Array):
        position, velocity = inner[0], inner[1]
        force = jnp.clip(action[0], -1.0, 1.0)
        velocity = velocity + force * power - 0.0025 * jnp.cos(3 * position)
        velocity = jnp.clip(velocity, -max_speed, max_speed)
        position = jnp.clip(position + velocity, min_position, max_position)
        # Inelastic left wall, under gymnasium's condition: stopped only while pressing into it.
        velocity = jnp.where((position == min_position) & (velocity < 0), 0.0, velocity)
        terminated = (position >= goal_position) & (velocity >= goal_velocity)
        reward = jnp.where(terminated, 100.0, 0.0) - 0.1 * action[0] ** 2
        inner = jnp.stack([position, velocity])
        return inner, inner, reward, terminated

    return _Core(reset, step, Box(low=[-1.0], high=[1.0]), default_episode_length=999, clips_actions=True)


def _swimmer_core() -> _Core:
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
    return _Core(reset, step, Box(ctrl_range[:, 0], ctrl_range[:, 1]), default_episode_length=1000)


# brax's humanoid.py sets these MJX solver options for its humanoid: Newton with 1 iteration and
# 4 line-search steps instead of the model file's 8 and 50. brax's HumanoidStandup loads the same
# body but keeps the file's options; with these it steps about 2.5x faster on GPU (6.5x on a
# 2-core CPU with 64 envs).
_FAST_HUMANOID_SOLVER = {
    "opt.solver": mujoco.mjtSolver.mjSOL_NEWTON,
    "opt.disableflags": mujoco.mjtDisableBit.mjDSBL_EULERDAMP,
    "opt.iterations": 1,
    "opt.ls_iterations": 4,
}


def _brax_core(brax_name: str, solver_options: dict[str, Any] | None = None) -> _Core:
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

    return _Core(reset, step, action_spec, default_episode_length=1000)


# Builders run only in make_env: loading a model costs about a second, compiling it far more.
_CORE_BUILDERS: dict[str, Callable[[], _Core]] = {
    "mountaincar": _mountaincar_core,
    "swimmer": _swimmer_core,
    "halfcheetah": functools.partial(_brax_core, "halfcheetah"),
    "humanoid": functools.partial(_brax_core, "humanoid"),
    "humanoidstandup": functools.partial(_brax_core, "humanoidstandup", _FAST_HUMANOID_SOLVER),
    "ant": functools.partial(_brax_core, "ant"),
    "hopper": functools.partial(_brax_core, "hopper"),
    "walker2d": functools.partial(_brax_core, "walker2d"),
}
ENV_NAMES: tuple[str, ...] = tuple(_CORE_BUILDERS)


def _strip_weak_types(tree: Any) -> Any:
    """Makes every leaf a strongly typed array of its dtype.

    Python scalars in env code give weakly typed arrays; a state whose leaves change between weak
    and strong from one step to the next makes jit compile the step again (brax's PPO does the
    same for this reason).
    """

    def strong(leaf):
        leaf = jnp.asarray(leaf)
        return leaf.astype(leaf.dtype)

    return jax.tree.map(strong, tree)


def _where_done(done: jax.Array, if_done: Any, if_not_done: Any) -> Any:
    """Per env, picks the pytree `if_done` where done [B] holds, else `if_not_done`."""

    def select(leaf_if_done, leaf_if_not_done):
        mask = done.reshape(done.shape + (1,) * (leaf_if_done.ndim - 1))
        return jnp.where(mask, leaf_if_done, leaf_if_not_done)

    return jax.tree.map(select, if_done, if_not_done)


def _split_each(keys: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Splits raw keys [B, 2] into (carried keys [B, 2], keys to use now [B, 2])."""
    split = jax.vmap(jax.random.split)(keys)
    return split[:, 0], split[:, 1]


class VectorEnv:
    """num_envs copies of one environment with a time limit and automatic resets.

    `reset` and `step` are pure and jittable; the object itself only holds static
    configuration, so it is hashable and safe to close over in jitted code.

    Attributes:
        name: one of `ENV_NAMES`.
        num_envs: B, the number of environments stepped together.
        observation_size: O, the length of one observation.
        action_spec: the box actions are clipped to, of dimension D.
        episode_length: the time limit; an episode still running after this many steps is
            truncated.
    """

    def __init__(self, name: str, num_envs: int, episode_length: int, core: _Core):
        self.name = name
        self.num_envs = num_envs
        self.episode_length = episode_length
        self.action_spec = core.action_spec
        self._core = core
        one_key = jax.ShapeDtypeStruct((2,), jnp.uint32)
        self.observation_size = jax.eval_shape(core.reset, one_key)[1].shape[-1]

    def __repr__(self) -> str:
        return (
            f"VectorEnv(name={self.name!r}, num_envs={self.num_envs}, "
            f"episode_length={self.episode_length})"
        )

    def _reset_each(self, keys: jax.Array) -> tuple[Any, jax.Array]:
        inner, obs = jax.vmap(self._core.reset)(keys)
        return _strip_weak_types((inner, obs.astype(jnp.float32)))

    def reset(self, key: jax.Array) -> EnvState:
        """Starts B new episodes.

        Args:
            key: one PRNG key, raw ([2] uint32) or typed.

        Returns:
            The state of B freshly reset envs, each from its own random draw, and the states
            they restart from after their first episode, drawn apart.
        """
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        env_keys, reset_keys = _split_each(jax.random.split(key, self.num_envs))
        inner, obs = self._reset_each(reset_keys)
        carried_keys, next_keys = _split_each(env_keys)
        next_inner, next_obs = self._reset_each(next_keys)
        zeros = jnp.zeros(self.num_envs, jnp.float32)
        no = jnp.zeros(self.num_envs, bool)
        no_steps = jnp.zeros(self.num_envs, jnp.int32)
        return EnvState(
            inner=inner,
            obs=obs,
            reward=zeros,
            terminated=no,
            truncated=no,
            final_obs=obs,
            episode_step=no_steps,
            episode_return=zeros,
            completed_return=zeros,
            completed_length=no_steps,
            next_inner=next_inner,
            next_obs=next_obs,
            key=carried_keys,
        )

    def refresh_resets(self, state: EnvState) -> EnvState:
        """Draws a new random initial state for every env to restart from when its episode ends.

        Between two refreshes an env that finishes twice restarts from the same state; the
        trainer refreshes once per rollout.
        """
        carried_keys, next_keys = _split_each(state.key)
        next_inner, next_obs = self._reset_each(next_keys)
        return state.replace(next_inner=next_inner, next_obs=next_obs, key=carried_keys)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """Steps all B envs once and resets those whose episode ended.

        Args:
            state: the current state.
            action: [B, D] float32; clipped to `action_spec` here, except by an env that
                clips what its reference clips itself (MountainCar, whose cost is of the raw action).

        Returns:
            The next state. Where an episode ended, `final_obs` holds its last observation,
            `completed_return`/`completed_length` its return and length, and `inner`/`obs` the
            env's `next_inner`/`next_obs`.
        """
        spec = self.action_spec
        action = jnp.asarray(action, jnp.float32)
        if not self._core.clips_actions:
            action = jnp.clip(action, spec.low, spec.high)
        inner, obs, reward, terminated = jax.vmap(self._core.step)(state.inner, action)
        inner, obs, reward, terminated = _strip_weak_types(
            (inner, obs.astype(jnp.float32), reward.astype(jnp.float32), terminated.astype(bool))
        )
        episode_step = state.episode_step + 1
        episode_return = state.episode_return + reward
        truncated = (episode_step >= self.episode_length) & ~terminated
        done = terminated | truncated

        # The initial states are drawn in advance: a batched MJX reset costs up to a quarter of
        # a step, and a lax.cond that skipped it on steps where no env finished would become a
        # select, computing it at every step, under the trainer's vmap over seeds.
        restarted_inner, restarted_obs = _where_done(done, (state.next_inner, state.next_obs), (inner, obs))
        return EnvState(
            inner=restarted_inner,
            obs=restarted_obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            final_obs=obs,
            episode_step=jnp.where(done, 0, episode_step),
            episode_return=jnp.where(done, 0.0, episode_return),
            completed_return=jnp.where(done, episode_return, 0.0),
            completed_length=jnp.where(done, episode_step, 0),
            next_inner=state.next_inner,
            next_obs=state.next_obs,
            key=state.key,
        )


def make_env(name: str, num_envs: int, episode_length: int | None = None) -> VectorEnv:
    """Builds `num_envs` copies of environment `name` behind one batched interface.

    Args:
        name: one of `ENV_NAMES`.
        num_envs: B >= 1.
        episode_length: time limit in steps; None takes the reference limit (999 for
            mountaincar, as gymnasium's MountainCarContinuous-v0; 1000 for the MuJoCo envs).

    Returns:
        The environment; compiling its `reset`/`step` is left to the caller's jit.

    Raises:
        ValueError: unknown name (checked before any model is loaded), num_envs < 1 or
            episode_length < 1.
    """
    if name not in _CORE_BUILDERS:
        raise ValueError(f"Unknown environment {name!r}; valid names: {', '.join(ENV_NAMES)}.")
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}.")
    if episode_length is not None and episode_length < 1:
        raise ValueError(f"episode_length must be at least 1, got {episode_length}.")
    core = _CORE_BUILDERS[name]()
    if episode_length is None:
        episode_length = core.default_episode_length
    return VectorEnv(name, num_envs, episode_length, core)
