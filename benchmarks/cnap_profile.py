"""Where CNAP's time goes, beside the PPO Baseline, on one device.

For the same env, batch and widths as `throughput.py` (default: humanoid, the `fast` preset's
2048 envs, 10,240-sample minibatches, N = 11, K = 10):

* compile: seconds to lower and to compile (AOT, `jit(...).lower(...).compile()`) the whole
  `Trainer.run` program of one update, for PPO and for CNAP at each `--gnn-steps`;
* parts: milliseconds of the jitted, vmapped pieces of one CNAP forward pass over the
  rollout's batch of observations (encoder + tree growth, executor rounds, heads), of the
  gradients through the first two, of the whole forward pass, and of one minibatch gradient
  step, beside PPO's;
* kernels: instructions of the optimized program of one minibatch step outside loops
  (fusions, library calls, copies), a proxy for the kernels it launches;
* work: XLA's count of the floating-point operations and bytes accessed by the forward pass
  and the minibatch step, and the rates they ran at, against which the card's peak says
  whether a part is bound by arithmetic or by something else (memory, launches);
* with `--flat-optimizer`, the same minibatch step with clipping and Adam on one flat vector
  of all parameters (`ppo.flat_optimizer`, off by default: it changes the global norm's
  summation order) instead of leaf by leaf.

  python benchmarks/cnap_profile.py --json-out profile.json [--trace-dir DIR]
"""

from __future__ import annotations

import dataclasses
import functools
import json
import re
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from throughput import benchmark_config

from cnap_jax.agents import acting
from cnap_jax.agents.cnap import CNAPNetwork, execute_tree
from cnap_jax.training.loop import make_optimizer, make_train, minibatch_step
from cnap_jax.training.records import Batch, OptimizationState

# Instructions that move no data or only name a buffer: they launch nothing.
FREE_OPCODES = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast", "after-all", "partition-id"}


@dataclasses.dataclass(frozen=True)
class Args:
    """Profile settings."""

    env: str = "humanoid"
    """Environment."""
    num_envs: int = 2048
    """Parallel environments: the batch of one rollout step."""
    unroll_length: int = 160
    """Steps per env per rollout (sets the update's batch, so the minibatch size)."""
    num_minibatches: int = 32
    """Minibatches per epoch."""
    sampler: str = "manual_gaussian"
    """CNAP neighbour sampler."""
    neighbours: int = 10
    """K."""
    gnn_steps: tuple[int, ...] = (1, 2)
    """Tree depths to profile."""
    tree_precisions: tuple[str, ...] = ("default",)
    """CNAP: matmul algorithms of the tree to profile at each depth (`agent.tree_precision`)."""
    flat_optimizer: bool = False
    """Also time the minibatch step with the optimizer on one flat parameter vector (`ppo.flat_optimizer`)."""
    skip_compile: bool = False
    """Leave out the compile seconds of one `Trainer.run` update (the physics' share dominates them)."""
    repeats: int = 20
    """Timed calls per part (after one compiling call); the median is reported."""
    trace_dir: str | None = None
    """Also write a `jax.profiler` trace of CNAP's minibatch step here (TensorBoard / Perfetto)."""
    json_out: str | None = None
    """Also write the results as JSON here."""


def median_milliseconds(fn, *args, repeats: int) -> float:
    """Median wall time of `fn(*args)` over `repeats` calls, after one untimed call (which compiles a jitted `fn`)."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def launched_instructions(compiled_text: str) -> dict[str, int]:
    """Counts the optimized ENTRY computation's instructions by opcode, leaving out those that launch nothing."""
    entry = compiled_text[compiled_text.index("\nENTRY"):]
    entry = entry[: entry.index("\n}")]
    counts: dict[str, int] = {}
    for opcode in re.findall(r"=\s*[^=]*?\s([a-z][a-z0-9-]*)\(", entry):
        if opcode not in FREE_OPCODES:
            counts[opcode] = counts.get(opcode, 0) + 1
    return dict(sorted(counts.items(), key=lambda item: -item[1]))


def xla_work(compiled, milliseconds: float) -> dict[str, float]:
    """XLA's floating-point operations and bytes accessed of a compiled program (a loop's body counted once), and their rates."""
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost  # a list of one dict in older jax
    gflop, gbytes = cost.get("flops", 0.0) / 1e9, cost.get("bytes accessed", 0.0) / 1e9
    return {"gflop": gflop, "gbytes": gbytes, "gflop_per_s": gflop / milliseconds * 1e3,
            "gbytes_per_s": gbytes / milliseconds * 1e3}


def compile_seconds(trainer) -> dict[str, float]:
    """Seconds to lower and to compile one update of `trainer.run`."""
    state = jax.block_until_ready(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    start = time.perf_counter()
    lowered = jax.jit(functools.partial(trainer.run, num_updates=1)).lower(state)
    lowered_at = time.perf_counter()
    lowered.compile()
    return {"lower_s": lowered_at - start, "compile_s": time.perf_counter() - lowered_at}


def minibatch(trainer, params, size: int, key: jax.Array) -> Batch:
    """A minibatch of `size` random observations, keys and bins, shaped as the update sees them."""
    obs_key, agent_key, bins_key = jax.random.split(key, 3)
    observation_size, action_dim = trainer.env.observation_size, trainer.env.action_spec.dim
    obs = jax.random.normal(obs_key, (size, observation_size))
    bins = jax.random.randint(bins_key, (size, action_dim), 0, trainer.agent.num_bins)
    zeros = jnp.zeros((size,))
    return Batch(obs=obs, agent_key=jax.random.split(agent_key, size), bins=bins, log_prob=zeros, value=zeros,
                 next_obs=obs, advantage=jax.random.normal(key, (size,)), target=zeros)


def profile_agent(trainer, args: Args) -> dict:
    """Forward-pass and minibatch-step timings and the minibatch step's instruction count."""
    agent, config = trainer.agent, trainer.config
    params = agent.init(jax.random.PRNGKey(0), trainer.env.observation_size)
    batch = minibatch(trainer, params, config.ppo.minibatch_size, jax.random.PRNGKey(1))
    rollout_obs, rollout_keys = batch.obs[: args.num_envs], batch.agent_key[: args.num_envs]
    forward = jax.jit(functools.partial(acting.batched_apply, agent)).lower(params, rollout_obs, rollout_keys).compile()
    result = {"forward_ms": median_milliseconds(forward, params, rollout_obs, rollout_keys, repeats=args.repeats)}
    result["forward_work"] = xla_work(forward, result["forward_ms"])
    flat_config = dataclasses.replace(config, ppo=dataclasses.replace(config.ppo, flat_optimizer=True))
    optimizers = {"": trainer.optimizer} | ({"_flat": make_optimizer(flat_config)} if args.flat_optimizer else {})
    for suffix, optimizer in optimizers.items():
        optimization = OptimizationState(params=params, opt_state=optimizer.init(params), key=jax.random.PRNGKey(2))
        step = jax.jit(functools.partial(minibatch_step, agent=agent, optimizer=optimizer, config=config))
        step = step.lower(optimization, batch).compile()
        milliseconds = median_milliseconds(step, optimization, batch, repeats=args.repeats)
        result[f"minibatch_step{suffix}_ms"] = milliseconds
        result[f"minibatch_step{suffix}_instructions"] = launched_instructions(step.as_text())
        result[f"minibatch_step{suffix}_work"] = xla_work(step, milliseconds)
        if suffix == "" and args.trace_dir and config.agent.kind == "cnap":
            with jax.profiler.trace(args.trace_dir):
                jax.block_until_ready(step(optimization, batch))
    if config.agent.kind == "cnap":
        result.update(cnap_parts(agent, params, rollout_obs, rollout_keys, args))
    return result


def cnap_parts(agent, params, obs: jax.Array, keys: jax.Array, args: Args) -> dict[str, float]:
    """Milliseconds of the forward pass's three parts over `obs [B, O]`, and of the first two's gradients.

    The gradients are those the loss takes through each part: growing the tree, of the node
    and edge latents it feeds the executor with respect to the parameters; executing it, of
    the root's latent with respect to those latents (the processor is frozen).
    """
    grow = jax.jit(jax.vmap(functools.partial(agent.network.apply, method=CNAPNetwork.grow_tree), in_axes=(None, 0, 0)))
    tree = grow(params, obs, keys)
    execute = jax.jit(jax.vmap(execute_tree, in_axes=(None, 0, 0)))
    root = execute(agent.processor_params, tree.node_latents, tree.edge_latents)
    read_out = jax.jit(jax.vmap(functools.partial(agent.network.apply, method=CNAPNetwork.read_out), in_axes=(None, 0, 0)))

    def grown_latents(params):
        grown = grow(params, obs, keys)
        return sum(leaf.sum() for leaf in jax.tree.leaves((grown.node_latents, grown.edge_latents)))

    def executed_root(node_latents, edge_latents):
        return execute(agent.processor_params, node_latents, edge_latents).sum()

    return {
        "grow_tree_ms": median_milliseconds(grow, params, obs, keys, repeats=args.repeats),
        "grow_tree_grad_ms": median_milliseconds(jax.jit(jax.grad(grown_latents)), params, repeats=args.repeats),
        "execute_tree_ms": median_milliseconds(execute, agent.processor_params, tree.node_latents, tree.edge_latents,
                                               repeats=args.repeats),
        "execute_tree_grad_ms": median_milliseconds(jax.jit(jax.grad(executed_root, argnums=(0, 1))), tree.node_latents,
                                                    tree.edge_latents, repeats=args.repeats),
        "read_out_ms": median_milliseconds(read_out, params, tree.embedding, root, repeats=args.repeats),
    }


def main(args: Args) -> None:
    device = jax.devices()[0]
    results = {"args": dataclasses.asdict(args), "device": device.device_kind, "jax": jax.__version__, "agents": {}}
    variants = [("ppo", 1, "default")] + [
        ("cnap", depth, precision) for depth in args.gnn_steps for precision in args.tree_precisions]
    for agent, depth, precision in variants:
        config = benchmark_config(args.env, agent, args.sampler, args.num_envs, args.unroll_length, 8,
                                  args.num_minibatches, 1, neighbours=args.neighbours, gnn_steps=depth,
                                  tree_precision=precision)
        trainer = make_train(config)
        name = "ppo" if agent == "ppo" else f"cnap_d{depth}" + ("" if precision == "default" else f"_{precision}")
        measured = {} if args.skip_compile else compile_seconds(trainer)
        measured |= profile_agent(trainer, dataclasses.replace(
            args, trace_dir=f"{args.trace_dir}/{name}" if args.trace_dir else None))
        results["agents"][name] = measured
        # Printed as soon as measured, so a run cut short keeps what it has.
        print(json.dumps({name: measured}), flush=True)
    ppo = results["agents"]["ppo"]
    results["minibatch_step_over_ppo"] = {
        name: part["minibatch_step_ms"] / ppo["minibatch_step_ms"] for name, part in results["agents"].items()}
    print(json.dumps(results, indent=2))
    if args.json_out:
        with open(args.json_out, "w") as file:
            json.dump(results, file, indent=2, default=np.asarray)


if __name__ == "__main__":
    main(tyro.cli(Args))
