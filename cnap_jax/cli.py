"""`python -m cnap_jax.train`: train with a preset, evaluate, and write a run folder."""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import tqdm
import tyro

from cnap_jax.config import ConfigError, TrainConfig, preset, validate
from cnap_jax.envs import make_env
from cnap_jax.evaluation import evaluate
from cnap_jax.plotting import plot_learning_curves
from cnap_jax.train import Trainer, make_train


@dataclasses.dataclass(frozen=True)
class TrainArgs:
    """Train a CNAP or PPO Baseline agent, evaluate it and save the run."""

    env: str
    """Environment: mountaincar, swimmer, halfcheetah, humanoid, humanoidstandup, ant, hopper, walker2d."""
    agent: str = "ppo"
    """Agent: ppo (the paper's PPO Baseline) or cnap."""
    preset: str = "paper"
    """Hyperparameters: paper (the paper's regime) or fast (thousands of parallel envs, for a GPU)."""
    seeds: int = 1
    """Seeds trained at once under jax.vmap."""
    seed: int = 0
    """Base seed."""
    total_steps: int | None = None
    """Environment steps to train for; default: the preset's."""
    num_envs: int | None = None
    """Parallel environments; default: the preset's."""
    bins: int | None = None
    """Bins per action dimension; default: the preset's."""
    executor: str | None = None
    """CNAP executor: erdos_renyi (CNAP-R) or binary (CNAP-B); default: the preset's."""
    sampler: str | None = None
    """CNAP neighbour sampler: expand_all, manual_gaussian, learned_gaussian, reuse_policy, learned_sampling, uniform."""
    neighbours: int | None = None
    """CNAP: K, actions expanded per tree node; default: the preset's."""
    gnn_steps: int | None = None
    """CNAP: d, tree depth and executor rounds (1-3); default: the preset's."""
    transition_coef: float | None = None
    """CNAP: weight of the transition model's TransE loss; default: the preset's."""
    eval_episodes: int = 100
    """Evaluation episodes per seed."""
    out: Path = Path("runs")
    """Folder that receives the run folder."""


def config_from_args(args: TrainArgs) -> TrainConfig:
    """The preset for `args.env`, with the command line's overrides applied."""
    config = preset(args.env, args.preset)
    ppo = config.ppo
    if args.total_steps is not None:
        ppo = dataclasses.replace(ppo, total_steps=args.total_steps)
    if args.num_envs is not None:
        ppo = dataclasses.replace(ppo, num_envs=args.num_envs)
    overrides = {
        "kind": args.agent,
        "num_bins": args.bins,
        "executor": args.executor,
        "sampler": args.sampler,
        "num_neighbours": args.neighbours,
        "gnn_steps": args.gnn_steps,
        "transition_coef": args.transition_coef,
    }
    agent = dataclasses.replace(config.agent, **{k: v for k, v in overrides.items() if v is not None})
    config = dataclasses.replace(
        config, agent=agent, ppo=ppo, seed=args.seed, num_seeds=args.seeds, eval_episodes=args.eval_episodes
    )
    validate(config)
    return config


def chunk_size(num_updates: int, target_chunks: int = 20) -> int:
    """The largest divisor of num_updates that still gives about `target_chunks` reports."""
    wanted = max(1, num_updates // target_chunks)
    return max(d for d in range(1, wanted + 1) if num_updates % d == 0)


def train_with_progress(trainer: Trainer, keys: jax.Array) -> tuple[object, dict[str, np.ndarray], float]:
    """Trains all seeds in jitted chunks, reporting return and steps/s between chunks.

    Returns the final states, metrics `[S, U]` per key, and the training wall time.
    """
    config = trainer.config
    num_updates = config.ppo.num_updates
    chunk = chunk_size(num_updates)
    init = jax.jit(jax.vmap(trainer.init))
    run_chunk = jax.jit(jax.vmap(lambda state: trainer.run(state, chunk)))
    states = init(keys)
    history: list[dict[str, np.ndarray]] = []
    steps_per_chunk = chunk * config.ppo.batch_size * config.num_seeds
    start = time.perf_counter()
    with tqdm.tqdm(total=num_updates * config.ppo.batch_size, unit="step", unit_scale=True, desc="train") as bar:
        for index in range(num_updates // chunk):
            chunk_start = time.perf_counter()
            states, metrics = run_chunk(states)
            metrics = jax.device_get(metrics)
            history.append(metrics)
            returns = metrics["train/episode_return"]
            postfix = {"return": f"{np.nanmean(returns):.2f}" if np.isfinite(returns).any() else "n/a"}
            if index > 0:  # The first chunk's time is mostly compilation.
                postfix["steps/s"] = f"{steps_per_chunk / (time.perf_counter() - chunk_start):,.0f}"
            bar.set_postfix(postfix)
            bar.update(chunk * config.ppo.batch_size)
    elapsed = time.perf_counter() - start
    metrics = {name: np.concatenate([h[name] for h in history], axis=1) for name in history[0]}
    return states, metrics, elapsed


def write_metrics_csv(metrics: dict[str, np.ndarray], path: Path) -> None:
    """One row per (seed, update)."""
    names = sorted(metrics)
    num_seeds, num_updates = metrics[names[0]].shape
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["seed", "update"] + names)
        for seed in range(num_seeds):
            for update in range(num_updates):
                writer.writerow([seed, update + 1] + [float(metrics[name][seed, update]) for name in names])


def summarize(returns: np.ndarray) -> dict[str, float]:
    """Mean and std over all episodes `[S, E]`, and the std of the per-seed means."""
    return {
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "std_over_seeds": float(returns.mean(axis=1).std()),
        "episodes": int(returns.size),
    }


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(TrainArgs, args=argv)
    try:
        config = config_from_args(args)
        trainer = make_train(config)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    ppo = config.ppo
    print(
        f"{config.env}: agent {config.agent.kind}, {config.num_seeds} seed(s), {ppo.num_updates} updates of "
        f"{ppo.num_envs} envs x {ppo.unroll_length} steps ({ppo.num_updates * ppo.batch_size:,} steps), "
        f"{config.agent.num_bins} bins, devices {jax.devices()}"
    )
    base_key = jax.random.PRNGKey(config.seed)
    train_keys = jax.random.split(jax.random.fold_in(base_key, 0), config.num_seeds)
    eval_keys = jax.random.split(jax.random.fold_in(base_key, 1), config.num_seeds)

    states, metrics, train_seconds = train_with_progress(trainer, train_keys)

    eval_env = make_env(config.env, config.eval_episodes, config.episode_length)
    results = {}
    for mode, greedy in (("greedy", True), ("sampled", False)):
        run_eval = jax.jit(
            jax.vmap(
                lambda params, stats, key: evaluate(
                    trainer.agent, params, stats, key, env=eval_env, config=config, greedy=greedy
                )
            )
        )
        returns = np.asarray(run_eval(states.params, states.obs_stats, eval_keys))
        results[mode] = summarize(returns)
        print(
            f"eval/{mode}_return: {results[mode]['mean']:.2f} +- {results[mode]['std']:.2f} "
            f"over {config.eval_episodes} episodes x {config.num_seeds} seed(s) "
            f"(std of seed means {results[mode]['std_over_seeds']:.2f})"
        )

    run_dir = (args.out / f"{config.env}-{config.agent.kind}-{time.strftime('%Y%m%d-%H%M%S')}").absolute()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))
    (run_dir / "eval.json").write_text(
        json.dumps({**results, "train_seconds": train_seconds, "jax": jax.__version__}, indent=2)
    )
    write_metrics_csv(metrics, run_dir / "metrics.csv")
    plot_learning_curves(
        {config.agent.kind: (metrics["train/env_steps"][0], metrics["train/episode_return"])},
        run_dir / "learning_curve.png",
        title=config.env,
    )
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(run_dir / "params", {"params": states.params, "obs_stats": states.obs_stats})
    print(f"trained in {train_seconds:.1f} s; run folder: {run_dir}")
    return 0
