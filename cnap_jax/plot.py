"""`python -m cnap_jax.plot RUN_DIR [RUN_DIR ...]`: learning curves of several runs on one figure.

Each curve is the mean over seeds with a shaded band of one standard deviation, against
environment steps, as in the paper's figures. Curves are labelled with the paper's agent
names (PPO, CNAP-R, CNAP-B) unless `--labels` says otherwise; runs with the same label are
pooled, so that seeds trained in separate runs form one curve. Runs that a default label would
pool must differ in their seeds alone, and have base seeds of their own (another env, sampler or
number of bins needs `--labels`).
A sampler-lanes run (`--lane-samplers`) draws one curve per sampler, `LABEL sampler`.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import tyro

from cnap_jax.config import ConfigError, TrainConfig
from cnap_jax.failures import check_writable_file
from cnap_jax.runs.curves import FIGURE_FORMATS, curves_by_sampler, paper_label, plot_learning_curves
from cnap_jax.runs.folder import RunFolder, read_run_file
from cnap_jax.training.checkpoints import training_differences


@dataclasses.dataclass(frozen=True)
class PlotArgs:
    """Draw the learning curves of run folders on one figure (mean over seeds and a band of one std)."""

    run_dirs: tyro.conf.Positional[tuple[Path, ...]]
    """Run folders written by python -m cnap_jax.train."""
    out: Path = Path("learning_curves.png")
    """The figure to write; its extension names the format (png, pdf, svg, ...)."""
    metric: str = "train/episode_return"
    """Column of metrics.csv to draw, e.g. train/episode_return or loss/value."""
    labels: tuple[str, ...] | None = None
    """One label per run folder; runs with the same label are pooled over their seeds. Default: PPO, CNAP-R or CNAP-B."""
    title: str | None = None
    """Figure title; default: the runs' environments."""


def curves_from_runs(
    run_dirs: list[Path], labels: list[str] | None = None, metric: str = "train/episode_return"
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[str]]:
    """The curves of `plot_learning_curves` from run folders, and the runs' environments.

    Returns:
      label -> (environment steps `[U]`, metric `[S, U]` pooled over the label's runs; each
      sampler of a lanes run apart), and the environment names in order of first appearance.

    Raises:
      ValueError: no run folder is given, a run's config.json or metrics.csv does not read
        (the message names the file), a run lacks the metric, `labels` does not match
        `run_dirs`, a folder is given twice, runs with one label were trained for different
        numbers of steps, or runs with one default label differ in more than their seeds or
        share a base seed.
    """
    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"give one label per run folder: {len(labels)} labels for {len(run_dirs)} folders.")
    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    first_run_by_label: dict[str, tuple[Path, TrainConfig]] = {}
    base_seeds: dict[str, set[int]] = {}
    envs: list[str] = []
    if not run_dirs:
        raise ValueError("give at least one run folder.")
    if metric == "update":
        raise ValueError("--metric update is the update's number, not a metric; choose a column such as train/episode_return.")
    if len({Path(run_dir).resolve() for run_dir in run_dirs}) < len(run_dirs):
        raise ValueError("a run folder is given twice; its seeds would count twice.")
    for index, run_dir in enumerate(run_dirs):
        folder = RunFolder(Path(run_dir))
        config = read_run_file(folder.config_path, folder.read_config)
        metrics = read_run_file(folder.metrics_path, folder.read_metrics)
        if not metrics["update"].size:
            raise ValueError(f"{run_dir}/{folder.metrics_path.name} holds no logged update yet.")
        for column in (metric, "train/env_steps"):
            if column not in metrics:
                raise ValueError(f"{run_dir}/{folder.metrics_path.name} has no column {column!r}.")
        if labels is not None:
            label = labels[index]
        else:
            label = paper_label(config.agent.kind, config.agent.executor)
            first_dir, first_config = first_run_by_label.setdefault(label, (Path(run_dir), config))
            same_seeds = dataclasses.replace(config, seed=first_config.seed, num_seeds=first_config.num_seeds)
            if differing := sorted(training_differences(first_config, same_seeds)):
                raise ValueError(
                    f"{first_dir} and {run_dir} would be pooled as {label!r} but differ in {', '.join(differing[:3])}"
                    + (" and more" if len(differing) > 3 else "") + "; label them apart with --labels."
                )
            if config.seed in (seeds := base_seeds.setdefault(label, set())):
                raise ValueError(f"{run_dir} and another run pooled as {label!r} share the base seed {config.seed}, so they "
                                 "trained the same seeds; pool runs of other --seed values, or label them apart with --labels.")
            seeds.add(config.seed)
        run_curves = curves_by_sampler(label, metrics["train/env_steps"][0], metrics[metric], config.seeds_by_sampler())
        for curve_label, (steps, values) in run_curves.items():
            if curve_label in curves:
                pooled_steps, pooled_values = curves[curve_label]
                if not np.array_equal(pooled_steps, steps):
                    raise ValueError(
                        f"the runs labelled {curve_label!r} differ in their environment steps; label them apart with --labels."
                    )
                values = np.concatenate([pooled_values, values])
            curves[curve_label] = (steps, values)
        if config.env not in envs:
            envs.append(config.env)
    return curves, envs


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(PlotArgs, args=argv, prog="python -m cnap_jax.plot")
    try:
        check_writable_file(args.out, "--out", "learning_curves.png", FIGURE_FORMATS)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        curves, envs = curves_from_runs(list(args.run_dirs), list(args.labels) if args.labels else None, args.metric)
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    title = args.title if args.title is not None else ", ".join(envs)
    ylabel = "episode return" if args.metric == "train/episode_return" else args.metric
    args.out.parent.mkdir(parents=True, exist_ok=True)
    plot_learning_curves(curves, args.out, title=title, ylabel=ylabel)
    seeds = ", ".join(f"{label} ({values.shape[0]} seed(s))" for label, (_, values) in curves.items())
    print(f"wrote {args.out}: {seeds}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
