"""Learning curves in the paper's style: mean over seeds with a shaded band."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_learning_curves(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str = ""
) -> None:
    """Draws one line per label: mean over seeds and a band of one std.

    Args:
      curves: label -> (env steps `[U]`, returns `[S, U]`); NaN marks updates with no
        finished episode and is skipped.
      path: PNG to write.
      title: figure title.
    """
    figure, axis = plt.subplots(figsize=(5, 3.5))
    for label, (steps, returns) in curves.items():
        returns = np.atleast_2d(returns)
        keep = np.isfinite(returns).any(axis=0)
        mean = np.nanmean(returns[:, keep], axis=0)
        std = np.nanstd(returns[:, keep], axis=0)
        (line,) = axis.plot(steps[keep], mean, label=label)
        axis.fill_between(steps[keep], mean - std, mean + std, color=line.get_color(), alpha=0.25)
    axis.set_xlabel("environment steps")
    axis.set_ylabel("episode return")
    axis.set_title(title)
    axis.legend()
    axis.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
