"""Env-steps/s of one training program against its number of seeds, in the paper's regime.

The paper's regime (2048 transitions per update from 32 envs x 64 steps, 10 epochs x 32
minibatches of 64) is latency-bound on a GPU: each update is 64 sequential env steps and
320 sequential minibatch steps on tiny arrays. This measures how the rate of one program
(all seeds in one `jax.vmap`, as the CLI trains them) grows with the number of seeds, which
says how many runs one program can hold before the GPU is busy. With `--lane-samplers`,
each program trains those samplers side by side (the seeds split among them), as
`experiments/mujoco_figures.py` trains a figure's four samplers.

  python benchmarks/seed_lanes.py --env humanoid --agent cnap --seeds 5 20
  python benchmarks/seed_lanes.py --seeds 20 --lane-samplers manual_gaussian learned_gaussian reuse_policy learned_sampling
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time

import jax
import tyro
from throughput import benchmark_config

from cnap_jax.training.loop import make_train
from cnap_jax.training.seeds import vmap_seeds


@dataclasses.dataclass(frozen=True)
class Args:
    """Seed-lane benchmark settings."""

    env: str = "humanoid"
    """Environment."""
    agent: str = "cnap"
    """ppo (the baseline) or cnap."""
    sampler: str = "manual_gaussian"
    """CNAP neighbour sampler."""
    lane_samplers: tuple[str, ...] = ()
    """CNAP: samplers trained side by side in each program instead of --sampler alone."""
    seeds: tuple[int, ...] = (5, 20)
    """Numbers of seeds to time, one program each."""
    num_envs: int = 32
    """Parallel environments per seed."""
    unroll_length: int = 64
    """Steps per env per rollout."""
    num_epochs: int = 10
    """PPO epochs per rollout."""
    num_minibatches: int = 32
    """Minibatches per epoch."""
    updates: int = 3
    """Timed PPO iterations (after one compile call of the same length)."""
    json_out: str | None = None
    """Also write the results as JSON lines here."""


def steps_per_second(args: Args, num_seeds: int) -> dict:
    """Env steps/s of all seeds together, compilation excluded, and the program's peak bytes."""
    config = benchmark_config(
        args.env, args.agent, args.sampler, args.num_envs, args.unroll_length, args.num_epochs, args.num_minibatches,
        args.updates, num_seeds=num_seeds,
    )
    config = dataclasses.replace(config, agent=dataclasses.replace(config.agent, lane_samplers=args.lane_samplers))
    trainer = make_train(config)
    keys = jax.random.split(jax.random.PRNGKey(0), num_seeds)
    states = jax.block_until_ready(jax.jit(trainer.init_seeds)(keys))
    run = jax.jit(vmap_seeds(functools.partial(trainer.run, num_updates=args.updates)))
    compile_start = time.perf_counter()
    states, _ = jax.block_until_ready(run(states))
    first_call_seconds = time.perf_counter() - compile_start
    start = time.perf_counter()
    jax.block_until_ready(run(states))
    seconds = time.perf_counter() - start
    device = jax.devices()[0]
    return {
        "env": args.env, "agent": args.agent, "samplers": config.agent.samplers, "seeds": num_seeds,
        "env_steps_per_second": args.updates * config.ppo.batch_size * num_seeds / seconds,
        "seconds_per_update": seconds / args.updates,
        "first_call_seconds": first_call_seconds,
        "peak_bytes": (device.memory_stats() or {}).get("peak_bytes_in_use"),
        "device": device.device_kind, "jax": jax.__version__,
    }


def main(args: Args) -> None:
    for num_seeds in args.seeds:
        result = steps_per_second(args, num_seeds)
        print(json.dumps(result), flush=True)
        if args.json_out:
            with open(args.json_out, "a") as file:
                file.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main(tyro.cli(Args))
