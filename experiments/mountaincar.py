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
import json
import subprocess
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
    max_tree_leaves: int | None = None
    """Skip CNAP variants whose expand-all tree has more leaves (bins^steps) than this; None runs all."""
    results_dir: Path = RESULTS
    """Folder of `mountaincar_rows.json` (rows measured so far, continued) and the tables written from it."""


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
    states, metrics = jax.jit(trainer.train_seeds)(keys, shared)
    training_returns = jax.device_get(metrics["train/episode_return"])
    eval_env = make_env("mountaincar", args.eval_episodes)
    returns = evaluate_seeds(
        trainer.agent, states.params, states.obs_stats, eval_keys(config), env=eval_env, config=config, modes=("sampled",)
    )["sampled"]
    return returns, training_returns, time.perf_counter() - start


@dataclasses.dataclass(frozen=True)
class Row:
    """One variant's measured result, as stored in `mountaincar_rows.json`."""

    mean: float
    """Mean evaluation return over all episodes of all seeds."""
    std: float
    """Its std over all episodes of all seeds."""
    seed_means: list[float]
    """Per seed, the mean evaluation return."""
    training_means: list[float]
    """Per seed, the mean of the 20 training rollouts' mean episode returns."""
    training_goal_rollouts: list[int]
    """Per seed, the training rollouts whose mean episode return was positive."""
    seconds: float
    """Wall time of the row: compilation, its share of pre-training, training, evaluation."""
    device: str
    """Where it ran."""
    code: str = "unknown"
    """The commit of the code that measured it (`+changes`: with uncommitted changes; `unknown`: not a git checkout or not recorded)."""


def measure(variant: Variant, args: Args, pretrained: dict[int, PretrainedTransition], code: str) -> Row:
    returns, training_returns, seconds = run_variant(variant, args, pretrained)
    return Row(
        mean=float(returns.mean()),
        std=float(returns.std()),
        seed_means=returns.mean(axis=1).tolist(),
        training_means=np.nanmean(training_returns, axis=1).tolist(),
        training_goal_rollouts=(training_returns > 0).sum(axis=1).tolist(),
        seconds=seconds,
        device=jax.devices()[0].device_kind,
        code=code,
    )


def code_version() -> str:
    """`git`'s short commit of this checkout, `+changes` if its tracked files differ from it; `unknown` without git."""
    def git(*command: str) -> str:
        return subprocess.run(["git", *command], cwd=RESULTS.parent, capture_output=True, text=True, check=True).stdout.strip()

    try:
        return git("rev-parse", "--short", "HEAD") + ("+changes" if git("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def row_key(variant: Variant) -> str:
    return f"{variant.agent}/{variant.bins}/{variant.gnn_steps}"


def tree_leaves(variant: Variant) -> int:
    """Leaves of the expand-all tree on MountainCar's one action dimension (0 for PPO)."""
    return 0 if variant.agent == "ppo" else variant.bins**variant.gnn_steps


def write_results(rows: dict[str, Row], args: Args) -> None:
    """`mountaincar.md` and `mountaincar_per_seed.csv` from the measured rows; unmeasured ones say so."""
    lines = ["# MountainCarContinuous-v0: ours beside the paper's", "",
             f"{args.seeds} seeds x {args.eval_episodes} evaluation episodes per row, sampled policy; "
             "mean +- std over all episodes of all seeds (the std of the per-seed means in brackets). "
             "A seed is solved when its mean evaluation return is positive (the goal's +100 outweighs the action cost); "
             "'reaching the goal in training' counts the seeds with a training rollout of positive mean return; "
             "'training episodes' is the other reading of the paper's protocol: the mean return of the 100 training "
             "episodes (the mean of the 20 rollouts' mean episode returns), mean +- std over seeds. "
             "Seconds: the row's wall time (compilation, training, evaluation; the transition pre-training, shared by "
             "all CNAP rows with the same bins, counts to the first of them). Command: `python experiments/mountaincar.py`; "
             "it keeps each measured row in `mountaincar_rows.json` and measures only the missing ones.", ""]
    for table, (title, variants) in TABLES.items():
        lines += [f"## {title}", "", "| model | bins | GNN steps | ours | paper | seeds solved | seeds reaching the goal in training | "
                  "ours, training episodes | seconds | device | code |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for variant in variants:
            paper = PAPER.get(variant)
            paper_text = f"{paper[0]:.2f} +- {paper[1]:.2f}" if paper else "n/a"
            row = rows.get(row_key(variant))
            if row is None:
                lines.append(f"| {variant.label} | {variant.bins} | {variant.gnn_steps} | not run | {paper_text} | | | | | | |")
                continue
            seeds, training = np.asarray(row.seed_means), np.asarray(row.training_means)
            lines.append(
                f"| {variant.label} | {variant.bins} | {variant.gnn_steps} | {row.mean:.2f} +- {row.std:.2f} ({seeds.std():.2f}) | "
                f"{paper_text} | {(seeds > 0).sum()}/{len(seeds)} | {(np.asarray(row.training_goal_rollouts) > 0).sum()}/{len(seeds)} | "
                f"{training.mean():.2f} +- {training.std():.2f} | {row.seconds:.0f} | {row.device} | {row.code} |"
            )
        lines.append("")
    (args.results_dir / "mountaincar.md").write_text("\n".join(lines))
    with (args.results_dir / "mountaincar_per_seed.csv").open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["agent", "bins", "gnn_steps", "seed", "mean_return", "mean_training_return", "training_rollouts_reaching_goal"])
        for key, row in rows.items():
            agent, bins, gnn_steps = key.split("/")
            for seed, values in enumerate(zip(row.seed_means, row.training_means, row.training_goal_rollouts)):
                writer.writerow([agent, bins, gnn_steps, seed, f"{values[0]:.4f}", f"{values[1]:.4f}", values[2]])


def main(args: Args) -> None:
    args.results_dir.mkdir(parents=True, exist_ok=True)
    store = args.results_dir / "mountaincar_rows.json"
    settings = {"seeds": args.seeds, "eval_episodes": args.eval_episodes, "seed": args.seed}
    saved = json.loads(store.read_text()) if store.exists() else {"settings": settings, "rows": {}}
    if saved["settings"] != settings:
        raise SystemExit(f"error: {store} holds rows measured with {saved['settings']}, not {settings}; move it away first.")
    rows = {key: Row(**row) for key, row in saved["rows"].items()}
    pretrained: dict[int, PretrainedTransition] = {}
    code = code_version()  # Before the first row rewrites the tracked results.
    start = time.perf_counter()
    for table in args.tables:
        for variant in TABLES[table][1]:
            key = row_key(variant)
            if key in rows:
                continue
            if args.max_tree_leaves is not None and tree_leaves(variant) > args.max_tree_leaves:
                print(f"skipped {key}: {tree_leaves(variant)} tree leaves > --max-tree-leaves {args.max_tree_leaves}", flush=True)
                continue
            rows[key] = measure(variant, args, pretrained, code)
            saved["rows"] = {k: dataclasses.asdict(v) for k, v in rows.items()}
            store.write_text(json.dumps(saved, indent=1))
            write_results(rows, args)
            print(f"{key}: {rows[key].mean:.2f} +- {rows[key].std:.2f}, {rows[key].seconds:.0f} s", flush=True)
    write_results(rows, args)
    print(f"done in {time.perf_counter() - start:.0f} s; {len(rows)} rows measured; {args.results_dir / 'mountaincar.md'}")


if __name__ == "__main__":
    main(tyro.cli(Args))
