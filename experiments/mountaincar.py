"""MountainCarContinuous tables of the paper (Tables 1, 2, 3, 5, 6), ours beside the paper's.

Paper protocol: 100 training episodes (20 rollouts of 5 parallel 999-step episodes), then
the mean reward over 100 evaluation episodes, 10 seeds; all seeds of one configuration train
in one jax.vmap. Training and evaluation keys are derived apart (`cnap_jax.runs`), as in the
training CLI. Writes `experiments/results/mountaincar.md` and one CSV of per-seed returns.

  python experiments/mountaincar.py                 # every table
  python experiments/mountaincar.py --tables 1      # Table 1 only
"""

from __future__ import annotations

import csv
import dataclasses
import os
import time
from pathlib import Path

import script_path  # noqa: F401  (first: experiments/mujoco.py would shadow the mujoco package)

import jax
import numpy as np
import tyro

from cnap_jax.config import preset
from cnap_jax.envs import make_env
from cnap_jax.evaluation import evaluate_seeds
from cnap_jax.runs import eval_keys, train_keys
from cnap_jax.train import PretrainedTransition, make_train, vmap_seeds

RESULTS = Path(__file__).parent / "results"


@dataclasses.dataclass(frozen=True)
class Variant:
    """One row: an agent and its two ablated hyperparameters."""

    agent: str
    """'ppo', 'cnap_b' (binary executor) or 'cnap_r' (Erdős–Rényi executor)."""
    bins: int
    """N."""
    gnn_steps: int = 1
    """d."""

    @property
    def label(self) -> str:
        return {"ppo": "PPO Baseline", "cnap_b": "CNAP-B", "cnap_r": "CNAP-R"}[self.agent]


# The paper's numbers: (mean, std) of the reward over 100 episodes and 10 seeds.
PAPER = {
    Variant("ppo", 5): (-2.16, 1.25), Variant("ppo", 10): (-4.96, 1.24), Variant("ppo", 15): (-3.95, 0.77),
    Variant("cnap_b", 5): (29.46, 57.57), Variant("cnap_b", 10): (55.73, 45.10), Variant("cnap_b", 15): (22.79, 41.24),
    Variant("cnap_r", 5): (20.32, 53.13), Variant("cnap_r", 10): (63.41, 37.89), Variant("cnap_r", 15): (26.21, 46.44),
    Variant("cnap_b", 10, 2): (46.93, 44.13), Variant("cnap_b", 10, 3): (40.58, 48.20),
    Variant("cnap_r", 10, 2): (34.49, 47.77), Variant("cnap_r", 10, 3): (43.61, 46.16),
    Variant("cnap_r", 50): (-8.88, 1.13), Variant("cnap_r", 100): (-13.50, 1.60),
}

TABLES = {
    1: ("Table 1: 10 bins, 1 GNN step", [Variant(a, 10) for a in ("ppo", "cnap_b", "cnap_r")]),
    2: ("Table 2: action bins", [Variant(a, n) for a in ("ppo", "cnap_b", "cnap_r") for n in (5, 10, 15)]),
    3: ("Table 3: GNN steps, 10 bins", [Variant(a, 10, d) for a in ("cnap_b", "cnap_r") for d in (1, 2, 3)]),
    5: ("Table 5: CNAP-R, many bins, 1 GNN step", [Variant("cnap_r", n) for n in (10, 50, 100)]),
    6: ("Table 6: CNAP-R, GNN steps x bins", [Variant("cnap_r", n, d) for d in (1, 2, 3) for n in (5, 10, 15)]),
}


@dataclasses.dataclass(frozen=True)
class Args:
    """Which tables, how many seeds."""

    tables: tuple[int, ...] = (1, 2, 3, 5, 6)
    """Tables to reproduce."""
    seeds: int = 10
    """Training seeds per configuration (all in one jax.vmap)."""
    eval_episodes: int = 100
    """Evaluation episodes per seed."""
    seed: int = 0
    """Base seed."""


def run_variant(
    variant: Variant, args: Args, pretrained: dict[int, PretrainedTransition]
) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-seed evaluation returns `[S, E]` (sampled policy), the mean episode return of
    each training rollout `[S, 20]`, and the wall time in seconds.

    CNAP's pre-training on random episodes depends on the bins alone among the ablated
    settings (`Trainer.pretrained`), so it runs once per bin count, for all seeds, and is
    kept in `pretrained`; its time counts to the first row that needs it.
    """
    config = preset("mountaincar", "paper")
    agent = dataclasses.replace(
        config.agent,
        kind="ppo" if variant.agent == "ppo" else "cnap",
        executor="binary" if variant.agent == "cnap_b" else "erdos_renyi",
        num_bins=variant.bins,
        gnn_steps=variant.gnn_steps,
    )
    config = dataclasses.replace(config, agent=agent, num_seeds=args.seeds, seed=args.seed, eval_episodes=args.eval_episodes)
    start = time.perf_counter()
    trainer = make_train(config)
    keys = train_keys(config)
    if agent.kind == "cnap" and variant.bins not in pretrained:
        pretrained[variant.bins] = jax.jit(vmap_seeds(trainer.pretrained))(keys)
    shared = pretrained.get(variant.bins) if agent.kind == "cnap" else None
    states, metrics = jax.jit(vmap_seeds(trainer.train))(keys, shared)
    training_returns = np.asarray(metrics["train/episode_return"])
    eval_env = make_env("mountaincar", args.eval_episodes)
    returns = evaluate_seeds(
        trainer.agent, states.params, states.obs_stats, eval_keys(config), env=eval_env, config=config, modes=("sampled",)
    )["sampled"]
    return returns, training_returns, time.perf_counter() - start


def main(args: Args) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    device = jax.devices()[0].device_kind
    lines = [f"# MountainCarContinuous-v0: ours beside the paper's", "",
             f"{args.seeds} seeds x {args.eval_episodes} evaluation episodes per row, sampled policy; "
             f"mean +- std over all episodes of all seeds (the std of the per-seed means in brackets). "
             f"A seed is solved when its mean evaluation return is positive (the goal's +100 outweighs the action cost); "
             f"'reaching the goal in training' counts the seeds with a training rollout of positive mean return; "
             f"'training episodes' is the other reading of the paper's protocol: the mean return of the 100 training "
             f"episodes (the mean of the 20 rollouts' mean episode returns), mean +- std over seeds. "
             f"Device: {device}. Command: `python experiments/mountaincar.py --tables {' '.join(map(str, args.tables))}`.", ""]
    done: dict[Variant, tuple[np.ndarray, np.ndarray, float]] = {}
    pretrained: dict[int, PretrainedTransition] = {}
    start = time.perf_counter()
    with (RESULTS / "mountaincar_per_seed.csv").open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["agent", "bins", "gnn_steps", "seed", "mean_return", "mean_training_return", "training_rollouts_reaching_goal"])
        for table in args.tables:
            title, variants = TABLES[table]
            table_start = time.perf_counter()
            lines += [f"## {title}", "", "| model | bins | GNN steps | ours | paper | seeds solved | seeds reaching the goal in training | ours, training episodes | seconds |", "|---|---|---|---|---|---|---|---|---|"]
            for variant in variants:
                if variant not in done:
                    done[variant] = run_variant(variant, args, pretrained)
                    returns, training_returns, _ = done[variant]
                    for seed, (value, training) in enumerate(zip(returns.mean(axis=1), training_returns)):
                        writer.writerow([variant.agent, variant.bins, variant.gnn_steps, seed, f"{value:.4f}",
                                         f"{np.nanmean(training):.4f}", int((training > 0).sum())])
                    file.flush()
                returns, training_returns, seconds = done[variant]
                training_means = np.nanmean(training_returns, axis=1)
                paper = PAPER.get(variant)
                paper_text = f"{paper[0]:.2f} +- {paper[1]:.2f}" if paper else "n/a"
                ours = f"{returns.mean():.2f} +- {returns.std():.2f} ({returns.mean(axis=1).std():.2f})"
                lines.append(f"| {variant.label} | {variant.bins} | {variant.gnn_steps} | {ours} | {paper_text} | "
                             f"{(returns.mean(axis=1) > 0).sum()}/{len(returns)} | {(training_returns > 0).any(axis=1).sum()}/{len(returns)} | "
                             f"{training_means.mean():.2f} +- {training_means.std():.2f} | {seconds:.0f} |")
                print(lines[-1], flush=True)
            lines += ["", f"Table wall time: {time.perf_counter() - table_start:.0f} s (rows shared with earlier tables are not re-run).", ""]
    lines.append(f"All tables: {time.perf_counter() - start:.0f} s on {device}, {jax.device_count()} device(s), {os.cpu_count()} CPU cores.")
    (RESULTS / "mountaincar.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(tyro.cli(Args))
