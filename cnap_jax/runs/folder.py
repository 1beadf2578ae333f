"""`RunFolder`: where the files of a run folder lie, and writing and reading them.

A run folder of `python -m cnap_jax.train` holds `config.json`, `processes.jsonl`,
`checkpoints/` (see `cnap_jax.training.checkpoints`), `metrics.csv` and `tensorboard/` (see
`cnap_jax.training.metrics_log`), the lock `train.lock` (see `cnap_jax.runs.run_lock`), and
once the run is finished `eval.json`, `learning_curve.png` and `params/`. The modules named
own the formats of their parts and spell their names; `RunFolder` spells the others, and is
what the commands go through for all of them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import orbax.checkpoint as ocp

from cnap_jax.config import TrainConfig
from cnap_jax.failures import first_line, write_atomically
from cnap_jax.progress import PhaseSeconds
from cnap_jax.runs.episodes import summarize
from cnap_jax.runs.provenance import machine
from cnap_jax.runs.run_lock import LOCK_FILE, hold_run_folder
from cnap_jax.training.checkpoints import CHECKPOINT_DIR, CheckpointError, config_from_json, config_to_json, has_checkpoint
from cnap_jax.training.metrics_log import METRICS_FILE, TENSORBOARD_DIR, WANDB_DIR, read_metrics


def read_run_file(path: Path, read: Callable[[], Any]) -> Any:
    """`read()` of the run folder's file `path`, or a ValueError that names the file and why it does not read."""
    try:
        return read()
    except (OSError, ValueError, KeyError, TypeError, IndexError, CheckpointError) as error:
        raise ValueError(f"{path} does not read as a run folder's {path.name} ({type(error).__name__}: {first_line(error)}).") from error


@dataclasses.dataclass(frozen=True)
class RunFolder:
    """A run folder: the paths of its files, and their writing and reading."""

    path: Path
    """The folder, as given (absolute or relative)."""

    @property
    def config_path(self) -> Path:
        """The run's `TrainConfig` as JSON, written when the run starts."""
        return self.path / "config.json"

    @property
    def processes_path(self) -> Path:
        """One JSON line per training command of the run (of a multi-host run, its process 0's): a run resumed on other machines says so, and how each spent its seconds."""
        return self.path / "processes.jsonl"

    @property
    def eval_path(self) -> Path:
        """The final evaluation of a finished run."""
        return self.path / "eval.json"

    @property
    def learning_curve_path(self) -> Path:
        """The learning curve of a finished run (PNG)."""
        return self.path / "learning_curve.png"

    @property
    def params_path(self) -> Path:
        """Where a finished run keeps its final parameters and observation statistics (without optimizer state)."""
        return self.path / "params"

    @property
    def checkpoints_path(self) -> Path:
        """The orbax steps of the run's train state."""
        return self.path / CHECKPOINT_DIR

    @property
    def metrics_path(self) -> Path:
        """The metrics of every seed and update as CSV."""
        return self.path / METRICS_FILE

    def create(self) -> None:
        """Makes the folder and those above it, if missing."""
        self.path.mkdir(parents=True, exist_ok=True)

    def remove(self) -> None:
        """Deletes the folder and all in it, if it exists: a new run that failed before it trained, so that its name is free again."""
        shutil.rmtree(self.path, ignore_errors=True)

    def stopped_before_first_checkpoint(self) -> bool:
        """Whether the folder holds a run that stopped before anything worth keeping: a config.json of this package, no
        complete checkpoint, logged update, evaluation or final parameters, and nothing a run does not write before them
        (a folder of other files, or another program's config.json, is not such a run)."""
        if not self.config_path.exists() or self.has_checkpoint() or any(
            path.exists() for path in (self.eval_path, self.params_path)
        ):
            return False
        # The log is opened, empty, before update 0's checkpoint; a row in it is an update trained.
        if self.metrics_path.exists() and len(self.metrics_path.read_text().splitlines()) > 1:
            return False
        started_run_names = {
            self.config_path.name, self.processes_path.name, LOCK_FILE, CHECKPOINT_DIR, TENSORBOARD_DIR, METRICS_FILE, WANDB_DIR,
        }
        if any(path.name not in started_run_names for path in self.path.iterdir()):
            return False
        try:
            self.read_config()
        except (OSError, ValueError, CheckpointError):  # read_config's failures: not this package's config.
            return False
        return True

    def clear(self) -> None:
        """Deletes all it holds but the lock file, which the process that clears it holds."""
        for path in self.path.iterdir():
            if path.is_dir():
                shutil.rmtree(path)
            elif path.name != LOCK_FILE:
                path.unlink()

    def lock(self) -> contextlib.AbstractContextManager[None]:
        """`hold_run_folder`: this process's exclusive lock on the folder for the duration of a block."""
        return hold_run_folder(self.path)

    def holds_files(self) -> bool:
        """Whether the folder exists and holds anything but its lock file."""
        return self.path.exists() and any(path.name != LOCK_FILE for path in self.path.iterdir())

    def has_checkpoint(self, after: int = -1) -> bool:
        """Whether it holds a complete checkpoint of an update past `after`."""
        return has_checkpoint(self.path, after)

    def is_evaluated(self) -> bool:
        """Whether the run has finished and written its final evaluation."""
        return self.eval_path.exists()

    def write_config(self, config: TrainConfig) -> None:
        """Writes config.json."""
        write_atomically(self.config_path, json.dumps(config_to_json(config), indent=2))

    def read_config(self) -> TrainConfig:
        """The run's configuration.

        Raises:
          OSError, ValueError: config.json is missing or does not read as JSON.
          CheckpointError: it is not an object of this version's fields, or a value is not of its field's type.
        """
        return config_from_json(json.loads(self.config_path.read_text()))

    def record_process(self, resumed_at_update: int, executor_sha256: str | None = None) -> None:
        """Adds this process's line to processes.jsonl: the update it starts from (0: a new run), its machine, the time
        and, for CNAP, the checksum of the frozen executor it trains with (`executor_checksum`)."""
        self._write_processes([*self.read_processes(), {
            "resumed_at_update": resumed_at_update, **machine(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **({"executor_sha256": executor_sha256} if executor_sha256 is not None else {}),
        }])

    def trained_executor_sha256(self) -> str | None:
        """The checksum of the executor the run trained with, as its first process recorded it; None for other agents and older runs."""
        return next((process["executor_sha256"] for process in self.read_processes() if "executor_sha256" in process), None)

    def record_process_seconds(self, phases: PhaseSeconds) -> None:
        """Adds to this process's line of processes.jsonl (the last) its `seconds` by phase, with `compile` apart, and its `cache_hits`."""
        processes = self.read_processes()
        seconds = {"compile": phases.compile_seconds, **phases.running}
        processes[-1] = {**processes[-1], "seconds": {name: round(value, 1) for name, value in seconds.items()}, "cache_hits": phases.cache_hits}
        self._write_processes(processes)

    def _write_processes(self, processes: list[dict[str, Any]]) -> None:
        """Replaces processes.jsonl at once, so that a kill leaves it whole (appending could leave half a line)."""
        write_atomically(self.processes_path, "".join(json.dumps(process) + "\n" for process in processes))

    def read_processes(self) -> list[dict[str, Any]]:
        """The lines of processes.jsonl, oldest first; [] for a run folder from before that file.

        A last line without its newline (left by a process killed while appending it, before
        the file was replaced whole) is passed over.

        Raises:
          CheckpointError: a complete line is not a JSON object; the message names the file and the line.
        """
        if not self.processes_path.exists():
            return []
        lines = self.processes_path.read_text().splitlines(keepends=True)
        processes = []
        for number, line in enumerate(lines, start=1):
            if not line.endswith("\n"):
                break
            try:
                process = json.loads(line)
                what = f"{type(process).__name__}, not an object"
            except json.JSONDecodeError as error:
                process, what = None, error.msg
            if not isinstance(process, dict):
                raise CheckpointError(
                    f"{self.processes_path} line {number} is not a JSON object ({what}); mend or delete that line, which "
                    "records one process of the run (its machine, start and seconds)."
                ) from None
            processes.append(process)
        return processes

    def write_eval(
        self, returns: dict[str, np.ndarray], seeds_by_sampler: dict[str, np.ndarray], train_seconds: float, resumed_at_update: int
    ) -> None:
        """Writes eval.json: the summaries of each mode's returns `[S, E]`, per sampler lane too, and this process's training.

        Args:
          returns: mode ("greedy", "sampled") -> evaluation returns `[S, E]`.
          seeds_by_sampler: `TrainConfig.seeds_by_sampler()`; {} without sampler lanes.
          train_seconds: the wall time of this process's training chunks.
          resumed_at_update: the update this process started from; 0 for a new run.
        """
        lanes = {sampler: {mode: summarize(r[seeds]) for mode, r in returns.items()} for sampler, seeds in seeds_by_sampler.items()}
        evaluation = {
            **{mode: summarize(r) for mode, r in returns.items()},
            **({"lanes": lanes} if lanes else {}),
            "train_seconds": train_seconds, "resumed_at_update": resumed_at_update, **machine(),
        }
        write_atomically(self.eval_path, json.dumps(evaluation, indent=2))

    def read_eval(self) -> dict[str, Any]:
        """eval.json as written by `write_eval`; {} while the run is unfinished."""
        return json.loads(self.eval_path.read_text()) if self.is_evaluated() else {}

    def read_metrics(self) -> dict[str, np.ndarray]:
        """`metrics_log.read_metrics` of the folder: arrays `[S, U]` per metric, plus `update` `[U]`."""
        return read_metrics(self.path)

    def export_params(self, params: Any, obs_stats: Any) -> None:
        """Writes the final parameters and observation statistics of all seeds `[S, ...]` to params/."""
        with ocp.StandardCheckpointer() as exporter:
            exporter.save(self.params_path, {"params": params, "obs_stats": obs_stats}, force=True)

    def read_params(self, abstract_params: Any, abstract_obs_stats: Any) -> tuple[Any, Any]:
        """The parameters and observation statistics in params/, restored to the shapes of the abstract trees given."""
        with ocp.StandardCheckpointer() as reader:
            saved = reader.restore(self.params_path.absolute(), {"params": abstract_params, "obs_stats": abstract_obs_stats})
        return saved["params"], saved["obs_stats"]
