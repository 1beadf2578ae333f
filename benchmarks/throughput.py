"""Training throughput of cnap_jax's PPO against Brax's own PPO and the raw physics.

All three run in one process on the same env, number of envs, unroll length, epochs,
minibatches and network widths (3 hidden layers of 64); the defaults are the `fast` preset
on humanoid:

* physics: brax's raw env (no wrappers, no resets), `vmap(step)` scanned with random actions.
* vector_env: cnap_jax's VectorEnv (time limit, fresh random auto-resets), random actions.
* cnap_jax: `Trainer.run` (rollout with auto-reset + PPO update), env-steps per second.
* brax: `brax.training.agents.ppo.train`, its own `training/sps` of the training epochs.

Each timing excludes compilation (a first call compiles, the second is timed).

  python benchmarks/throughput.py --env humanoid --num-envs 2048
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time

import jax
import jax.numpy as jnp
import tyro

from cnap_jax.config import AgentConfig, PPOConfig, TrainConfig
from cnap_jax.envs import make_env
from cnap_jax.training.loop import make_train


@dataclasses.dataclass(frozen=True)
class Args:
    """Throughput benchmark settings."""

    env: str = "humanoid"
    """Environment (a brax env name for the brax comparison)."""
    num_envs: int = 2048
    """Parallel environments."""
    unroll_length: int = 160
    """Steps per env per rollout."""
    num_epochs: int = 8
    """PPO epochs per rollout."""
    num_minibatches: int = 32
    """Minibatches per epoch."""
    updates: int = 5
    """Timed PPO iterations (after one compile call of the same length)."""
    agent: str = "ppo"
    """cnap_jax agent: ppo (the baseline) or cnap."""
    sampler: str = "manual_gaussian"
    """CNAP neighbour sampler."""
    executor: str = "erdos_renyi"
    """CNAP executor name or directory (timing does not depend on its weights)."""
    neighbours: int = 10
    """CNAP: K."""
    gnn_steps: int = 1
    """CNAP: d."""
    tree_precision: str = "default"
    """CNAP: matmul algorithm of the tree (`agent.tree_precision`)."""
    flat_optimizer: bool = False
    """Clip and Adam on one flat parameter vector (`ppo.flat_optimizer`)."""
    skip_brax: bool = False
    """Measure only cnap_jax and the physics."""
    skip_physics: bool = False
    """Do not measure the physics and VectorEnv rates."""
    json_out: str | None = None
    """Also write the results as JSON here."""


def blocked(tree):
    return jax.block_until_ready(tree)


def random_action_steps_per_second(step, state, num_envs: int, low, high, steps: int) -> float:
    """Env steps per second of `step(state, actions [B, D])` scanned with uniform random actions."""

    @jax.jit
    def run(state, key):
        def body(state, key):
            action = jax.random.uniform(key, (num_envs, len(low)), minval=low, maxval=high)
            return step(state, action), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    blocked(run(state, jax.random.PRNGKey(1)))
    start = time.perf_counter()
    blocked(run(state, jax.random.PRNGKey(2)))
    return num_envs * steps / (time.perf_counter() - start)


def physics_steps_per_second(env_name: str, num_envs: int, steps: int) -> float:
    """Raw brax env steps per second: vmapped step, no time limit, no resets."""
    from brax import envs as brax_envs

    env = brax_envs.get_environment(env_name, backend="mjx")
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    bounds = jnp.ones(env.action_size)
    return random_action_steps_per_second(jax.vmap(env.step), state, num_envs, -bounds, bounds, steps)


def vector_env_steps_per_second(env_name: str, num_envs: int, steps: int) -> float:
    """cnap_jax's VectorEnv (time limit, fresh random auto-resets)."""
    env = make_env(env_name, num_envs)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    spec = env.action_spec
    return random_action_steps_per_second(env.step, state, num_envs, spec.low, spec.high, steps)


def benchmark_config(
    env: str, agent: str, sampler: str, num_envs: int, unroll_length: int, num_epochs: int, num_minibatches: int,
    updates: int, executor: str = "erdos_renyi", neighbours: int = 10, gnn_steps: int = 1, num_seeds: int = 1,
    tree_precision: str = "default", flat_optimizer: bool = False,
) -> TrainConfig:
    """The benchmarked training: `updates` PPO iterations, N = 11 bins, 3 x 64-wide networks."""
    ppo = PPOConfig(
        total_steps=updates * num_envs * unroll_length,
        num_envs=num_envs,
        unroll_length=unroll_length,
        num_epochs=num_epochs,
        num_minibatches=num_minibatches,
        flat_optimizer=flat_optimizer,
    )
    agent_config = AgentConfig(
        kind=agent, num_bins=11, hidden_size=64, embedding_size=64, sampler=sampler, executor=executor,
        num_neighbours=neighbours, gnn_steps=gnn_steps, tree_precision=tree_precision,
    )
    return TrainConfig(env=env, agent=agent_config, ppo=ppo, num_seeds=num_seeds)


def cnap_jax_steps_per_second(args: Args) -> float:
    config = benchmark_config(
        args.env, args.agent, args.sampler, args.num_envs, args.unroll_length, args.num_epochs, args.num_minibatches,
        args.updates, args.executor, args.neighbours, args.gnn_steps, tree_precision=args.tree_precision,
        flat_optimizer=args.flat_optimizer,
    )
    ppo = config.ppo
    trainer = make_train(config)
    run = jax.jit(functools.partial(trainer.run, num_updates=args.updates))
    state = blocked(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    state, _ = blocked(run(state))
    start = time.perf_counter()
    blocked(run(state))
    return args.updates * ppo.batch_size / (time.perf_counter() - start)


def restore_device_put_replicated() -> None:
    """Gives jax back `device_put_replicated`, which brax 0.14.2's training calls and jax 0.10 removed."""
    if not hasattr(jax, "device_put_replicated"):
        # Its documented behaviour (a leading device axis), enough for brax's pmap on one host.
        def device_put_replicated(tree, devices):
            return jax.tree.map(lambda x: jax.device_put(jnp.stack([x] * len(devices))), tree)

        jax.device_put_replicated = device_put_replicated


def brax_steps_per_second(args: Args) -> float:
    """Brax's PPO on the same settings; its `training/sps` excludes evaluation."""
    restore_device_put_replicated()
    from brax import envs as brax_envs
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    env = brax_envs.get_environment(args.env, backend="mjx")
    batch_size = args.num_envs // args.num_minibatches
    steps_per_iteration = args.num_envs * args.unroll_length
    sps: list[float] = []

    def progress(_, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    ppo.train(
        environment=env,
        num_timesteps=(args.updates + 1) * steps_per_iteration,
        episode_length=1000,
        num_envs=args.num_envs,
        unroll_length=args.unroll_length,
        batch_size=batch_size,
        num_minibatches=args.num_minibatches,
        num_updates_per_batch=args.num_epochs,
        num_evals=args.updates + 1,
        num_eval_envs=1,
        normalize_observations=True,
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(64,) * 3, value_hidden_layer_sizes=(64,) * 3
        ),
        progress_fn=progress,
        seed=0,
    )
    # The first training epoch includes compilation.
    timed = sps[1:] if len(sps) > 1 else sps
    return sum(timed) / len(timed)


def main(args: Args) -> None:
    device = jax.devices()[0]
    results = dataclasses.asdict(args) | {"device": device.device_kind, "jax": jax.__version__}

    def report(**measured):
        # Each number is printed as soon as it is measured, so a run cut short keeps them.
        results.update(measured)
        print(json.dumps(measured), flush=True)

    report(cnap_jax_sps=cnap_jax_steps_per_second(args))
    # Read right after cnap_jax's run, so that it is that run's peak.
    report(cnap_jax_peak_bytes=(device.memory_stats() or {}).get("peak_bytes_in_use"))
    if not args.skip_physics:
        steps = args.unroll_length * args.updates
        report(physics_sps=physics_steps_per_second(args.env, args.num_envs, steps))
        report(vector_env_sps=vector_env_steps_per_second(args.env, args.num_envs, steps))
        report(physics_over_cnap_jax=results["physics_sps"] / results["cnap_jax_sps"])
    if not args.skip_brax:
        report(brax_sps=brax_steps_per_second(args))
        report(cnap_jax_over_brax=results["cnap_jax_sps"] / results["brax_sps"])
    print(json.dumps(results, indent=2))
    if args.json_out:
        with open(args.json_out, "w") as file:
            json.dump(results, file, indent=2)


if __name__ == "__main__":
    main(tyro.cli(Args))
