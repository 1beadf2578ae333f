"""One registry of batched, auto-resetting, episode-limited JAX environments.

Each environment is written once as an unbatched functional core, `EnvCore` (`core.py`), with
`reset(key) -> (inner, obs)` and `step(inner, action) -> (inner, obs, reward, terminated)`
and no notion of time. `VectorEnv` (`vector_env.py`) is the one generic wrapper around a
core: it vmaps it over `num_envs` copies, applies the time limit, keeps truncation apart from
termination, tracks episode returns and lengths, and restarts every finished env from a random
initial state drawn in advance (`refresh_resets` draws new ones; the trainer does so once per
rollout). All of it is pure and jittable, so whole rollouts run inside `jax.lax.scan` on the
accelerator.

Environments (`ENV_NAMES`):
  mountaincar: gymnasium's MountainCarContinuous-v0, in plain JAX (`mountaincar.py`).
  swimmer: gymnasium's Swimmer-v5 on MuJoCo MJX (brax's swimmer refuses the mjx backend).
  halfcheetah, humanoid, humanoidstandup, ant, hopper, walker2d: brax's envs, mjx backend;
  humanoidstandup with the solver brax's humanoid uses (`FAST_HUMANOID_SOLVER`), not its own.
  (The MuJoCo ones are in `mujoco_envs.py`, imported when one of them is first built: MuJoCo,
  MJX and brax take about a second to import, which MountainCar runs need not pay.)
  `register_env` adds an env of one's own for the rest of the process (a builder of its
  `EnvCore`, and the shipped env whose presets it takes), or gives one of these another
  builder, e.g. with other MJX solver settings.

Typical use:
  env = make_env("hopper", num_envs=2048)
  state = jax.jit(env.reset)(jax.random.key(0))
  state = jax.jit(env.step)(state, actions)  # actions: [2048, env.action_spec.dim]
  state = jax.jit(env.refresh_resets)(state)  # now and then: new initial states for auto-resets
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from collections.abc import Callable
from typing import Any

import jax

from cnap_jax.config import add_env_name
from cnap_jax.envs.core import Box, EnvCore
from cnap_jax.envs.mountaincar import mountaincar_core
from cnap_jax.envs.vector_env import EnvState, VectorEnv

__all__ = [
    "ENV_NAMES", "FAST_HUMANOID_SOLVER", "Box", "EnvCore", "EnvState", "VectorEnv", "brax_core", "make_env",
    "mountaincar_core", "register_env", "swimmer_core",
]

_MUJOCO_ENVS_NAMES = ("FAST_HUMANOID_SOLVER", "brax_core", "swimmer_core")


def _from_mujoco_envs(name: str) -> Any:
    """`mujoco_envs.<name>`, importing MuJoCo, MJX and brax on first use."""
    return getattr(importlib.import_module("cnap_jax.envs.mujoco_envs"), name)


def __getattr__(name: str) -> Any:
    """`envs.brax_core`, `envs.swimmer_core` and `envs.FAST_HUMANOID_SOLVER`, from `mujoco_envs` on first use."""
    if name in _MUJOCO_ENVS_NAMES:
        return _from_mujoco_envs(name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _mujoco_builder(builder: str, *args: Any) -> Callable[[], EnvCore]:
    """`mujoco_envs.<builder>(*args)`, importing `mujoco_envs` only when it builds."""
    return lambda: _from_mujoco_envs(builder)(*args)


# Builders run only in make_env, once per env and process (see `_core`): loading a model costs
# about a second, tracing and compiling it far more.
_BUILDERS: dict[str, Callable[[], EnvCore]] = {
    "mountaincar": mountaincar_core,
    "swimmer": _mujoco_builder("swimmer_core"),
    "halfcheetah": _mujoco_builder("brax_core", "halfcheetah"),
    "humanoid": _mujoco_builder("brax_core", "humanoid"),
    "humanoidstandup": _mujoco_builder("humanoidstandup_core"),
    "ant": _mujoco_builder("brax_core", "ant"),
    "hopper": _mujoco_builder("brax_core", "hopper"),
    "walker2d": _mujoco_builder("brax_core", "walker2d"),
}
ENV_NAMES: tuple[str, ...] = tuple(_BUILDERS)
"""The shipped envs (`cnap_jax.config.ENVS`, which the configuration checks without importing jax)."""


def _check_name(name: str) -> None:
    if name not in _BUILDERS:
        raise ValueError(f"Unknown environment {name!r}; valid names: {', '.join(_BUILDERS)} (add one with register_env).")


def register_env(name: str, build: Callable[[], EnvCore], presets_like: str | None = None) -> None:
    """Makes `make_env(name, ...)` build env `name`'s core with `build()` from now on, in this process.

    An env of one's own, here a pure-JAX `EnvCore` (see `core.py`), takes the presets of the
    shipped env named by `presets_like` (bins, network sizes, PPO settings); configurations
    may then name it, and `make_train` trains it:

      register_env("point", point_core, presets_like="mountaincar")
      config = preset("point")

    A variant of one of `ENV_NAMES`, such as a brax env with other MJX solver settings
    (`benchmarks/solver_training.py`), keeps its presets:

      register_env("halfcheetah", functools.partial(brax_core, "halfcheetah", {"opt.iterations": 4}))

    Frames and videos (`cnap_jax.evaluate --frames/--video`) are drawn for the shipped envs
    only. A run of an added env is read back (`evaluate`, `load_policy`, `--resume`) in a
    process that has registered it too.

    Raises:
        ValueError: `name` is new and `presets_like` is not one of `ENV_NAMES`, or `name` is
            one of them and `presets_like` is given (its presets are its own), or `name` is not
            a word of letters, digits, `_`, `-` and `.` (it names run folders).
    """
    if name in ENV_NAMES:
        if presets_like is not None:
            raise ValueError(f"{name!r} is a shipped env, whose presets are its own; drop presets_like.")
    elif presets_like is not None or name not in _BUILDERS:  # An env added before keeps its presets unless given others.
        if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name):
            raise ValueError(f"an env's name is a word of letters, digits, '_', '-' and '.', as it names run folders; got {name!r}.")
        if presets_like not in ENV_NAMES:
            raise ValueError(f"{name!r} is a new env: name the shipped env whose presets it takes, presets_like= one of "
                             f"{', '.join(ENV_NAMES)}.")
        add_env_name(name, presets_like)
    _BUILDERS[name] = build
    _CORES.pop(name, None)


_CORES: dict[str, EnvCore] = {}
"""The cores `make_env` has built in this process, by env name."""


def _core(name: str) -> EnvCore:
    """Env `name`'s core, built on first use, with `reset` and `step` under `jax.jit`.

    Every VectorEnv of one env shares them, so a process traces one env's physics once per
    shape of its state, not once per program: its initialization, training and evaluation
    programs reuse the trace (MJX's step takes seconds to trace). XLA inlines the calls: on the
    CPU, humanoid's programs compiled in the same time with them as without.
    """
    if name not in _CORES:
        core = _BUILDERS[name]()
        _CORES[name] = dataclasses.replace(core, reset=jax.jit(core.reset), step=jax.jit(core.step))
    return _CORES[name]


def make_env(name: str, num_envs: int, episode_length: int | None = None) -> VectorEnv:
    """Builds `num_envs` copies of environment `name` behind one batched interface.

    Args:
        name: one of `ENV_NAMES`, or an env added by `register_env`.
        num_envs: B >= 1.
        episode_length: time limit in steps; None takes the reference limit (999 for
            mountaincar, as gymnasium's MountainCarContinuous-v0; 1000 for the MuJoCo envs).

    Returns:
        The environment; compiling its `reset`/`step` is left to the caller's jit.

    Raises:
        ValueError: unknown name (checked before any model is loaded), num_envs < 1 or
            episode_length < 1.
    """
    _check_name(name)
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}.")
    if episode_length is not None and episode_length < 1:
        raise ValueError(f"episode_length must be at least 1, got {episode_length}.")
    core = _core(name)
    if episode_length is None:
        episode_length = core.default_episode_length
    return VectorEnv(name, num_envs, episode_length, core)
