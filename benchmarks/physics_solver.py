"""Physics rate and random-action returns of a MuJoCo env under several MJX solver settings.

MJX's constraint solver runs `opt.iterations` Newton iterations of up to `opt.ls_iterations`
line-search steps each, inside while loops that a vmapped batch runs until its slowest env is
done. brax's HalfCheetah keeps its model file's 4 iterations and MuJoCo's 50 line-search steps;
its Humanoid (and cnap_jax's HumanoidStandup) use 1 and 4. This measures what the solver costs
per env step (jit(vmap(step)) under a scan, no agent) and how far each setting's dynamics move
from a converged solve (100 iterations, 50 line-search steps), by the return of the same
uniform random actions from the same start states.

  python benchmarks/physics_solver.py --env halfcheetah
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np
import tyro

from cnap_jax import envs

SOLVER_SETTINGS: dict[str, dict[str, Any] | None] = {
    "model file": None,
    "1 iteration, 4 line-search steps (brax's Humanoid)": envs.FAST_HUMANOID_SOLVER,
    "1 iteration, 50 line-search steps": {"opt.iterations": 1, "opt.ls_iterations": 50},
    "4 iterations, 4 line-search steps": {"opt.iterations": 4, "opt.ls_iterations": 4},
    "converged: 100 iterations, 50 line-search steps": {"opt.iterations": 100, "opt.ls_iterations": 50},
}
"""Overrides applied to the env's `System` (None: as brax loads it). brax's Humanoid settings also
disable Euler damping, so that row differs from the file in more than the solver's counts."""


@dataclasses.dataclass(frozen=True)
class Args:
    """Solver benchmark settings."""

    env: str = "halfcheetah"
    """A brax env on the mjx backend (halfcheetah, humanoid, humanoidstandup, ant, hopper, walker2d)."""
    num_envs: int = 32
    """Parallel environments (the figure runs' 32)."""
    unroll_length: int = 64
    """Env steps per timed scan (the figure runs' 64)."""
    repeats: int = 3
    """Timed scans after the compiling one; the fastest counts."""
    episode_length: int = 1000
    """Steps of the random-action episodes whose returns are compared."""


def random_rollout(core: Any, num_envs: int, length: int):
    """A jitted `(state, key) -> (state, rewards [T, B])` of uniform random actions."""
    low, high = core.action_spec.low, core.action_spec.high

    def rollout(state, key):
        def body(state, step_key):
            actions = jax.random.uniform(step_key, (num_envs, low.shape[0]), minval=low, maxval=high)
            state, _, reward, _ = jax.vmap(core.step)(state, actions)
            return state, reward

        return jax.lax.scan(body, state, jax.random.split(key, length))

    return jax.jit(rollout)


def measure(args: Args, solver_options: dict[str, Any] | None) -> dict[str, float]:
    """Env steps/s (all envs together), compile seconds and random-action returns of one setting."""
    core = envs.brax_core(args.env, solver_options)
    start_states, _ = jax.jit(jax.vmap(core.reset))(jax.random.split(jax.random.PRNGKey(0), args.num_envs))
    timed = random_rollout(core, args.num_envs, args.unroll_length)
    started = time.perf_counter()
    state, _ = jax.block_until_ready(timed(start_states, jax.random.PRNGKey(1)))
    compile_seconds = time.perf_counter() - started
    fastest = float("inf")
    for repeat in range(args.repeats):
        started = time.perf_counter()
        state, _ = jax.block_until_ready(timed(state, jax.random.PRNGKey(2 + repeat)))
        fastest = min(fastest, time.perf_counter() - started)
    # Termination is ignored: brax's HalfCheetah never terminates, and the comparison only needs
    # the same actions from the same states under each setting.
    _, rewards = random_rollout(core, args.num_envs, args.episode_length)(start_states, jax.random.PRNGKey(99))
    returns = np.asarray(rewards).sum(axis=0)
    return {
        "env_steps_per_second": args.num_envs * args.unroll_length / fastest,
        "compile_seconds": compile_seconds,
        "random_return_mean": float(returns.mean()),
        "random_return_std": float(returns.std()),
        "random_return_first_env": float(returns[0]),
    }


def main(args: Args) -> None:
    print(f"{args.env}, {args.num_envs} envs, {jax.devices()[0].device_kind}, jax {jax.__version__}")
    print("| solver | env steps/s | compile + first scan, s | random-action return over "
          f"{args.episode_length} steps, mean +- std over envs | env 0's return |")
    print("|---|---|---|---|---|")
    for label, options in SOLVER_SETTINGS.items():
        result = measure(args, options)
        print(f"| {label} | {result['env_steps_per_second']:,.0f} | {result['compile_seconds']:.1f} | "
              f"{result['random_return_mean']:.1f} +- {result['random_return_std']:.1f} | "
              f"{result['random_return_first_env']:.1f} |", flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
