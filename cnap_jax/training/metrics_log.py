"""Metrics of a run folder: `metrics.csv`, TensorBoard event files and, optionally, Weights & Biases.

Every metric the training loop returns is logged (`train/...`, `loss/...`, and CNAP's
transition-loss terms and sampler statistics when the agent has them), per seed and update;
the final evaluation adds `eval/...`. TensorBoard gets one folder per seed,
`tensorboard/seed_<i>/`, with environment steps on the x axis.

A resumed run first drops what was logged after its checkpoint, so that the files read as
if the run had never stopped: rows of `metrics.csv` past the checkpoint are removed, and
TensorBoard is told to purge the steps it will write again.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import typing
from pathlib import Path

import numpy as np
import tensorboardX

from cnap_jax.config import TrainConfig
from cnap_jax.failures import WriteFailed, write_atomically

METRICS_FILE = "metrics.csv"
TENSORBOARD_DIR = "tensorboard"
WANDB_DIR = "wandb"
"""What Weights & Biases writes in the run folder (`dir=` the run folder)."""


def _complete_lines(path: Path) -> list[str]:
    """The lines of a file that end with a newline (a process killed mid-write leaves one that does not)."""
    lines = path.read_text().splitlines(keepends=True)
    return [line for line in lines if line.endswith("\n")]


class MetricsLogDamaged(RuntimeError):
    """A resumed run's `metrics.csv` that does not read as its log; the message names the file and what to do."""


def _damaged(path: Path, what: str, last_update: int) -> MetricsLogDamaged:
    """The error for the log `path` of a run resumed from `last_update`, damaged as `what` says."""
    return MetricsLogDamaged(
        f"{path} is damaged ({what}); move it aside and resume again, which logs the updates after {last_update} to a new one."
    )


def _is_number(text: str) -> bool:
    """Whether `text` reads as a float (nan and inf included: the log records them as the NaN guard met them)."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def _truncate_metrics(path: Path, last_update: int) -> list[str] | None:
    """Keeps the header and the rows of updates up to `last_update`; replaces the file atomically.

    Returns:
      The header's columns; None if the file held no complete line (it is removed).

    Raises:
      MetricsLogDamaged: the header does not begin with `seed,update`, a row's update is not a number, or a row
        kept is not one number per column (the learning curve, drawn after the run's last update, reads them all).
    """
    lines = _complete_lines(path)
    if not lines:
        path.unlink()
        return None
    header = next(csv.reader([lines[0]]))
    if header[:2] != ["seed", "update"]:
        raise _damaged(path, "its first line is not a header that begins with seed,update", last_update)
    kept = [lines[0]]
    for number, line in enumerate(lines[1:], start=2):
        row = next(csv.reader([line]), [])
        if len(row) < 2 or not row[1].isdigit():
            raise _damaged(path, f"line {number} has no update number", last_update)
        if int(row[1]) <= last_update:
            if len(row) != len(header) or not row[0].isdigit() or not all(map(_is_number, row[2:])):
                raise _damaged(path, f"line {number} is not one number per column of its header", last_update)
            kept.append(line)
    write_atomically(path, "".join(kept))
    return header


def read_metrics(run_dir: Path) -> dict[str, np.ndarray]:
    """A run's `metrics.csv` as arrays `[S, U]` per metric, plus `update` `[U]`.

    Raises:
      FileNotFoundError: the run folder has no metrics.csv.
    """
    path = Path(run_dir) / METRICS_FILE
    rows = list(csv.DictReader(io.StringIO("".join(_complete_lines(path)))))
    seeds = sorted({int(row["seed"]) for row in rows})
    updates = sorted({int(row["update"]) for row in rows})
    names = [name for name in rows[0] if name not in ("seed", "update")] if rows else []
    metrics = {name: np.full((len(seeds), len(updates)), np.nan) for name in names}
    seed_index = {seed: i for i, seed in enumerate(seeds)}
    update_index = {update: i for i, update in enumerate(updates)}
    for row in rows:
        i, j = seed_index[int(row["seed"])], update_index[int(row["update"])]
        for name in names:
            metrics[name][i, j] = float(row[name])
    metrics["update"] = np.asarray(updates)
    return metrics


class RunLogger:
    """Writes a run's metrics to `metrics.csv`, TensorBoard and, if asked, Weights & Biases.

    Args:
      run_dir: the run folder.
      config: the run's configuration.
      resumed_from: the update of the checkpoint a resumed run continues from; what was
        logged after it is dropped. None for a new run.
      wandb_project: log to this Weights & Biases project too (needs `pip install wandb`);
        None: off.

    Raises:
      MetricsLogDamaged: a resumed run's metrics.csv does not read as its log (when opened, or
        at the first updates logged if its columns are not theirs).
    """

    def __init__(self, run_dir: Path, config: TrainConfig, resumed_from: int | None = None, wandb_project: str | None = None):
        self.run_dir = Path(run_dir)
        self.batch_size = config.ppo.batch_size
        self._csv_path = self.run_dir / METRICS_FILE
        self._resumed_from = resumed_from
        self._header = None
        if resumed_from is not None and self._csv_path.exists():
            self._header = _truncate_metrics(self._csv_path, resumed_from)
        self._csv_file = self._csv_path.open("a", newline="")
        self._names: list[str] | None = None
        # TensorBoard hides the events of earlier files from purge_step on.
        purge_step = None if resumed_from is None else resumed_from * self.batch_size + 1
        self._writers = [
            tensorboardX.SummaryWriter(str(self.run_dir / TENSORBOARD_DIR / f"seed_{seed}"), purge_step=purge_step)
            for seed in range(config.num_seeds)
        ]
        self._wandb = None
        if wandb_project is not None:
            self._wandb = _start_wandb(self.run_dir, config, wandb_project)

    def log_updates(self, metrics: dict[str, np.ndarray], first_update: int) -> None:
        """Logs a chunk of updates.

        Args:
          metrics: name -> `[S, C]` values of C consecutive updates.
          first_update: the update number (1-based) of the first column.
        """
        names = sorted(metrics)
        rows = io.StringIO()
        csv_rows = csv.writer(rows, lineterminator="\n")
        if self._names is None:
            columns = ["seed", "update"] + names
            if self._csv_file.tell() == 0:
                csv_rows.writerow(columns)
            elif self._header != columns:  # Rows under another header would be read as other metrics.
                raise _damaged(self._csv_path, "its header's columns are not this run's metrics", self._resumed_from)
            self._names = names
        num_seeds, num_updates = metrics[names[0]].shape
        for offset in range(num_updates):
            update = first_update + offset
            env_steps = update * self.batch_size
            for seed in range(num_seeds):
                values = [float(metrics[name][seed, offset]) for name in names]
                csv_rows.writerow([seed, update] + values)
                for name, value in zip(names, values):
                    if np.isfinite(value):  # NaN marks "no episode ended in this update".
                        self._writers[seed].add_scalar(name, value, env_steps)
            if self._wandb is not None:
                self._wandb.log({name: float(np.nanmean(metrics[name][:, offset])) for name in names}, step=update)
        try:
            self._csv_file.write(rows.getvalue())
            self._csv_file.flush()
        except OSError as error:
            raise WriteFailed(self._csv_path, len(rows.getvalue()), error) from error
        for writer in self._writers:
            writer.flush()

    def log_eval(self, returns: dict[str, np.ndarray], update: int) -> None:
        """Logs the final evaluation: mode -> returns `[S, E]`, as `eval/<mode>_return` and its std."""
        for seed, writer in enumerate(self._writers):
            for mode, mode_returns in returns.items():
                writer.add_scalar(f"eval/{mode}_return", float(mode_returns[seed].mean()), update * self.batch_size)
                writer.add_scalar(f"eval/{mode}_return_std", float(mode_returns[seed].std()), update * self.batch_size)
            writer.flush()
        if self._wandb is not None:
            self._wandb.log({f"eval/{mode}_return": float(r.mean()) for mode, r in returns.items()}, step=update)

    def close(self) -> None:
        self._csv_file.close()
        for writer in self._writers:
            writer.close()
        if self._wandb is not None:
            self._wandb.finish()


def _start_wandb(run_dir: Path, config: TrainConfig, project: str):
    """A Weights & Biases run named and identified by the run folder, so that --resume continues it."""
    try:
        import wandb  # Optional: only --wandb needs it.
    except ImportError as error:
        raise RuntimeError("--wandb needs the wandb package: pip install wandb") from error
    return wandb.init(
        project=project,
        name=run_dir.name,
        id=run_dir.name,
        resume="allow",
        dir=str(run_dir),
        config=dataclasses.asdict(config),
    )


class Logger(typing.Protocol):
    """What training logs to: `RunLogger`, or `SilentLogger` on the processes of a multi-host run that do not write."""

    def log_updates(self, metrics: dict[str, np.ndarray], first_update: int) -> None: ...

    def log_eval(self, returns: dict[str, np.ndarray], update: int) -> None: ...

    def close(self) -> None: ...


class SilentLogger:
    """A `Logger` that logs nothing: the processes of a multi-host run other than process 0, which logs."""

    def log_updates(self, metrics: dict[str, np.ndarray], first_update: int) -> None:
        del metrics, first_update

    def log_eval(self, returns: dict[str, np.ndarray], update: int) -> None:
        del returns, update

    def close(self) -> None:
        pass
