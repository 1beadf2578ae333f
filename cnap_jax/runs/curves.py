"""Learning curves in the paper's style: mean over seeds with a shaded band."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

# The object API draws without pyplot's global backend, so that plotting in a notebook or a
# headless process works alike.
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cnap_jax.executors import SHIPPED_EXECUTORS

FIGURE_FORMATS = tuple(name for name in FigureCanvasAgg.filetypes if name != "pgf")
"""The extensions `plot_learning_curves` can write: matplotlib's (png, pdf, svg, ...), but pgf, which needs a LaTeX install."""


def plot_learning_curves(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str = "", ylabel: str = "episode return"
) -> None:
    """Draws one line per label: mean over seeds and a band of one std.

    Args:
      curves: label -> (env steps `[U]`, returns `[S, U]`); NaN marks updates with no
        finished episode and is skipped.
      path: PNG to write.
      title: figure title.
      ylabel: y-axis label.
    """
    figure = Figure(figsize=(5, 3.5))
    axis = figure.subplots()
    for label, (steps, returns) in curves.items():
        draw_curve(axis, steps, returns, label)
    axis.set_xlabel("environment steps")
    axis.set_ylabel(ylabel)
    axis.set_title(title)
    axis.legend()
    axis.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def draw_curve(axis: Any, steps: np.ndarray, returns: np.ndarray, label: str, color: str | None = None) -> None:
    """One learning curve on a matplotlib axis: the mean over seeds `[S, U]` and a band of one std, NaNs skipped."""
    returns = np.atleast_2d(returns)
    keep = np.isfinite(returns).any(axis=0)
    mean = np.nanmean(returns[:, keep], axis=0)
    std = np.nanstd(returns[:, keep], axis=0)
    (line,) = axis.plot(steps[keep], mean, label=label, color=color)
    axis.fill_between(steps[keep], mean - std, mean + std, color=line.get_color(), alpha=0.25)


def curves_by_sampler(
    label: str, steps: np.ndarray, returns: np.ndarray, seeds_by_sampler: dict[str, np.ndarray]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """A run's curves: one per sampler of a sampler-lanes run (`"LABEL sampler"`), else one.

    Args:
      label: the run's label.
      steps: env steps `[U]`.
      returns: per-seed values `[S, U]`.
      seeds_by_sampler: `TrainConfig.seeds_by_sampler()`, {} without lanes.
    """
    if not seeds_by_sampler:
        return {label: (steps, returns)}
    return {f"{label} {sampler}": (steps, returns[seeds]) for sampler, seeds in seeds_by_sampler.items()}


def paper_label(agent_kind: str, executor: str) -> str:
    """The paper's name of an agent: PPO (the baseline), CNAP-R (Erdős–Rényi executor) or CNAP-B (binary); `CNAP (<executor>)` otherwise."""
    if agent_kind == "ppo":
        return "PPO"
    spec = SHIPPED_EXECUTORS.get(executor)
    return spec.paper_label if spec is not None and spec.paper_label is not None else f"CNAP ({executor})"
