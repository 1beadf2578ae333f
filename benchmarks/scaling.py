"""Data-parallel scaling: training env-steps per second on 1, 2, 4, ... devices of one host.

Each device count n trains `envs_per_device * n` environments with the environments sharded
over the first n devices (`cnap_jax.training.parallel`, `data` mode), so that the per-device work
stays fixed; one JSON line per n gives env-steps/s, the speed-up over one device and the
peak memory of each device used. Compilation is excluded. A multi-host run (the same command
on every host, see `initialize_distributed`) measures all the devices at once; process 0 prints
the line, with its own devices' peak memory.

  python benchmarks/scaling.py --env humanoid --envs-per-device 2048 --agent cnap
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax
import tyro

from cnap_jax.config import AgentConfig, PPOConfig, TrainConfig
from cnap_jax.training.loop import make_train
from cnap_jax.training.parallel import initialize_distributed, is_writer, make_mesh, parallel_functions


@dataclasses.dataclass(frozen=True)
class Args:
    """Scaling benchmark settings."""

    env: str = "humanoid"
    """Environment."""
    agent: str = "ppo"
    """ppo or cnap (K = 10, 1 GNN step, Manual-Gaussian)."""
    envs_per_device: int = 2048
    """Environments on each device."""
    unroll_length: int = 160
    """Steps per env per rollout (the fast preset's)."""
    num_epochs: int = 8
    """PPO epochs per rollout."""
    num_minibatches: int = 32
    """Minibatches per epoch."""
    updates: int = 3
    """Timed PPO iterations."""
    max_devices: int = 0
    """Largest device count to try (0: all devices)."""


def device_counts(available: int) -> list[int]:
    """1, 2, 4, ... devices up to `available`; of a multi-host run only `available`, since every process needs devices in the mesh."""
    if jax.process_count() > 1:
        return [available]
    counts, n = [], 1
    while n <= available:
        counts.append(n)
        n *= 2
    return counts


def measure(args: Args, num_devices: int) -> dict:
    num_envs = args.envs_per_device * num_devices
    config = TrainConfig(
        env=args.env,
        agent=AgentConfig(kind=args.agent, num_bins=11, hidden_size=64, embedding_size=64),
        ppo=PPOConfig(
            total_steps=args.updates * num_envs * args.unroll_length,
            num_envs=num_envs,
            unroll_length=args.unroll_length,
            num_epochs=args.num_epochs,
            num_minibatches=args.num_minibatches,
        ),
    )
    trainer = make_train(config)
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    init, run = parallel_functions(trainer, keys, make_mesh(num_devices), "data", args.updates)
    states, _ = jax.block_until_ready(run(init(keys)))
    start = time.perf_counter()
    jax.block_until_ready(run(states))
    elapsed = time.perf_counter() - start
    mine = [device for device in jax.devices()[:num_devices] if device.process_index == jax.process_index()]
    peaks = [(device.memory_stats() or {}).get("peak_bytes_in_use") for device in mine]
    return {"devices": num_devices, "num_envs": num_envs, "sps": args.updates * config.ppo.batch_size / elapsed, "peak_bytes": peaks}


def main(args: Args) -> None:
    available = jax.device_count() if args.max_devices == 0 else min(args.max_devices, jax.device_count())
    if jax.process_count() > 1 and available < jax.device_count():
        raise SystemExit(f"error: a run of {jax.process_count()} processes measures all {jax.device_count()} devices: drop --max-devices.")
    counts = device_counts(available)
    first = None
    for n in counts:
        result = measure(args, n) | {"env": args.env, "agent": args.agent, "device": jax.devices()[0].device_kind}
        first = first or result["sps"]
        result["speedup"] = result["sps"] / first  # Over the fewest devices measured: one, but on several hosts all.
        result["efficiency"] = result["speedup"] * counts[0] / n
        if is_writer():
            print(json.dumps(result), flush=True)


if __name__ == "__main__":
    arguments = tyro.cli(Args)
    initialize_distributed()
    main(arguments)
