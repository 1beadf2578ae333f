"""Checkpoints of a training run: atomic orbax steps, verified on restore, with fallback.

A run folder's `checkpoints/` holds one orbax step per saved update, named by the update
counter. Each step has two items:

* `state`: the whole `TrainState` of all seeds `[S, ...]` (parameters, optimizer state,
  normalizer statistics, environments, RNG keys and the update counter), so that a resumed
  run continues bitwise where the saved one was.
* `meta`: JSON with the update, the `TrainConfig`, the run's checkpoint settings and a
  SHA-256 of the state, which catches a corrupt step that still reads.

Orbax writes each step into a temporary folder and renames it when complete, so a process
killed while saving leaves no partial step behind. `restore_latest` tries the newest step
first and falls back to older ones, reporting why each newer one was rejected.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import shutil
import time
import types
import typing
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from cnap_jax.config import TrainConfig
from cnap_jax.failures import WriteFailed, first_line
from cnap_jax.gnn_executor.storage import ExecutorLoadError, params_sha256
from cnap_jax.training.parallel import to_host

CHECKPOINT_DIR = "checkpoints"
SET_ASIDE_DIR = "rejected_checkpoints"
"""Where `set_aside` moves rejected steps, so that nothing written is deleted."""


# save_interval_steps and create are set to what read_only implies, which orbax would warn about.
_READ_ONLY = ocp.CheckpointManagerOptions(read_only=True, save_interval_steps=0, create=False)


class _ReadOnlyNotice(logging.Filter):
    """Drops orbax's warning that a manager opened with `_READ_ONLY` is read only: it is, on purpose."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Given directory is read only")


logging.getLogger("absl").addFilter(_ReadOnlyNotice())


class CheckpointError(RuntimeError):
    """No usable checkpoint, or one trained with another configuration; the message says which and why."""


class NoUsableCheckpoint(CheckpointError):
    """Every checkpoint of a run is unusable; `reasons` says why for each step, the message also what to do."""

    def __init__(self, directory: Path, reasons: str):
        super().__init__(f"no usable checkpoint in {directory} ({reasons}); move {directory.parent} aside and train the run "
                         "again with the command that made it.")
        self.reasons = reasons


@dataclasses.dataclass(frozen=True)
class CheckpointSettings:
    """How often a run is checkpointed; saved with every step so that a resumed run keeps them."""

    every: int
    """Updates between checkpoints (the last update is always saved)."""
    keep: int
    """The most recent checkpoints kept on disk."""


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """A restored, verified checkpoint.

    Attributes:
      step: the update it was saved after.
      state: the `TrainState` of all seeds, host arrays `[S, ...]`.
      config: the configuration it was trained with.
      settings: its checkpoint settings.
      rejected: `(step, reason)` of every newer step that could not be used.
    """

    step: int
    state: Any
    config: TrainConfig
    settings: CheckpointSettings
    rejected: tuple[tuple[int, str], ...]


def config_to_json(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_json(data: dict, cls: type = TrainConfig) -> Any:
    """The inverse of `config_to_json`; fields missing from `data` take their defaults.

    Raises:
      CheckpointError: `data` is not a JSON object of `cls`'s fields, or a value is not of its field's type.
    """
    if not isinstance(data, dict):
        raise CheckpointError(f"the saved configuration is {type(data).__name__}, not a JSON object of {cls.__name__}'s fields.")
    fields = {field.name for field in dataclasses.fields(cls)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise CheckpointError(f"the saved configuration has fields this version does not know: {', '.join(unknown)}.")
    hints = typing.get_type_hints(cls)
    def field_value(name: str, value: Any) -> Any:
        if dataclasses.is_dataclass(hints[name]):
            return config_from_json(value, hints[name])
        if not _has_type(value, hints[name]):
            raise CheckpointError(f"the saved configuration's {name} is {value!r}, not of its type {getattr(hints[name], '__name__', hints[name])}")
        return tuple(value) if isinstance(value, list) else value  # JSON has no tuples; configs hash.

    return cls(**{name: field_value(name, value) for name, value in data.items()})


def _has_type(value: Any, hint: Any) -> bool:
    """Whether a JSON value is of a config field's type (bool, int, float, str, tuple[X, ...], X | None)."""
    if hint is float:  # JSON writes a whole float as it is, but a hand-written 1 is 1.0 too.
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint in (bool, str, type(None)):
        return isinstance(value, hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return any(_has_type(value, option) for option in typing.get_args(hint))
    if typing.get_origin(hint) is tuple:
        return isinstance(value, (list, tuple)) and all(_has_type(item, typing.get_args(hint)[0]) for item in value)
    return True


def _flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    """Nested dicts as one dict with dotted keys: {"ppo": {"gamma": 0.99}} -> {"ppo.gamma": 0.99}."""
    flat = {}
    for name, value in data.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{name}."))
        else:
            flat[prefix + name] = value
    return flat


def training_differences(first: TrainConfig, second: TrainConfig) -> list[str]:
    """The dotted names (`agent.sampler`) of the fields that change training and differ, in field order.

    `eval_episodes` only changes the final evaluation, so it is not one of them.
    """
    first_fields, second_fields = _flatten(config_to_json(first)), _flatten(config_to_json(second))
    return [name for name in first_fields if name != "eval_episodes" and first_fields[name] != second_fields[name]]


def config_differences(saved: TrainConfig, requested: TrainConfig) -> list[str]:
    """`field (saved X, requested Y)` for every field of `training_differences`."""
    saved_fields, requested_fields = _flatten(config_to_json(saved)), _flatten(config_to_json(requested))
    return [
        f"{name} (saved {saved_fields[name]!r}, requested {requested_fields[name]!r})"
        for name in training_differences(saved, requested)
    ]


def _is_empty(leaf: Any) -> bool:
    return math.prod(leaf.shape) == 0


def _fill_empty(tree: Any) -> Any:
    """Replaces zero-size leaves (MJX data has some) by one-element arrays: orbax refuses to save empty arrays."""
    return jax.tree.map(lambda leaf: np.zeros((1,), leaf.dtype) if _is_empty(leaf) else leaf, tree)


def _fill_empty_abstract(tree: Any) -> Any:
    return jax.tree.map(lambda leaf: jax.ShapeDtypeStruct((1,), leaf.dtype) if _is_empty(leaf) else leaf, tree)


def _unfill_empty(restored: Any, abstract: Any) -> Any:
    return jax.tree.map(
        lambda leaf, target: np.zeros(target.shape, target.dtype) if _is_empty(target) else leaf, restored, abstract
    )


class RunCheckpointer:
    """Saves a run's train state to `RUN_DIR/checkpoints` asynchronously, keeping the last `settings.keep`."""

    def __init__(self, run_dir: Path, config: TrainConfig, settings: CheckpointSettings):
        self.directory = (Path(run_dir) / CHECKPOINT_DIR).absolute()
        self.config = config
        self.settings = settings
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=settings.keep, create=True)
        )
        self._state_bytes = 0

    @contextlib.contextmanager
    def _writing(self) -> Iterator[None]:
        """Reports a failed write, this one's or an earlier one's that orbax finished in the background, as `WriteFailed`."""
        try:
            yield
        except Exception as error:  # noqa: BLE001 - orbax and tensorstore raise many kinds.
            raise WriteFailed(self.directory, self._state_bytes, error) from error

    def save(self, state: Any) -> int:
        """Starts writing `state` (all seeds, `[S, ...]`) as the step of its update counter; returns the step.

        The state is copied to the host here, so training may go on while orbax writes it.

        Raises:
          WriteFailed: this write, or the one before it, failed (a full disk, for example).
        """
        host_state = to_host(state)
        self._state_bytes = sum(np.asarray(leaf).nbytes for leaf in jax.tree.leaves(host_state))
        step = int(np.asarray(host_state.update).flat[0])  # Seeds train in lockstep.
        meta = {
            "update": step,
            "config": config_to_json(self.config),
            "settings": dataclasses.asdict(self.settings),
            "state_sha256": params_sha256(host_state),
            "jax_version": jax.__version__,
            "saved_at": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        with self._writing():
            self._manager.save(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardSave(_fill_empty(host_state)), meta=ocp.args.JsonSave(meta)),
            )
        return step

    def latest_step(self) -> int | None:
        """The newest step saved or being saved."""
        return self._manager.latest_step()

    def step_path(self, step: int) -> Path:
        return self.directory / str(step)

    def close(self) -> None:
        """Waits for pending writes to finish.

        Raises:
          WriteFailed: one of them failed.
        """
        # close() can raise the background write's error again: inside `_writing`, so that it too
        # becomes the one sentence of `WriteFailed` rather than replacing it with the raw error.
        with self._writing():
            try:
                self._manager.wait_until_finished()
            finally:
                self._manager.close()


def _restore_step(
    manager: ocp.CheckpointManager,
    step: int,
    abstract_state: Callable[[TrainConfig], Any],
    requested: TrainConfig | None,
) -> Checkpoint:
    meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
    config = config_from_json(meta["config"])
    if requested is not None:
        differences = config_differences(config, requested)
        if differences:
            raise CheckpointError(
                f"checkpoint {step} was trained with another configuration: {'; '.join(differences)}. "
                "Resume with the run's own settings (--resume RUN_DIR alone) or start a new run."
            )
    abstract = abstract_state(config)
    restored = manager.restore(
        step, args=ocp.args.Composite(state=ocp.args.StandardRestore(_fill_empty_abstract(abstract)))
    ).state
    state = _unfill_empty(restored, abstract)
    if params_sha256(state) != meta["state_sha256"]:
        raise ValueError("its contents do not match the checksum written with it")
    settings = CheckpointSettings(**meta["settings"])
    return Checkpoint(step=step, state=state, config=config, settings=settings, rejected=())


_LISTING_ATTEMPTS = 5
"""How often `restore_latest` lists a run's steps again when a live run removes one while orbax lists them."""


def check_holds_checkpoints(run_dir: Path) -> None:
    """Raises CheckpointError, in one sentence, unless `run_dir` holds a checkpoints folder."""
    if not Path(run_dir).exists():
        raise CheckpointError(f"{run_dir}: there is no such folder.")
    if not (Path(run_dir) / CHECKPOINT_DIR).is_dir():
        raise CheckpointError(f"{run_dir} holds no {CHECKPOINT_DIR}/ folder: it is not a run folder of cnap_jax.train, or its "
                              "run is still starting or stopped before its first checkpoint (then start it again with the command that made it).")


def restore_latest(
    run_dir: Path,
    abstract_state: Callable[[TrainConfig], Any],
    requested: TrainConfig | None = None,
) -> Checkpoint:
    """The newest checkpoint of a run that reads and matches its checksum.

    Args:
      run_dir: the run folder.
      abstract_state: the `jax.ShapeDtypeStruct` tree of the train state `[S, ...]` of a
        configuration (e.g. `jax.eval_shape` of the vmapped `Trainer.init`).
      requested: if given, the configuration the caller means to continue with; a checkpoint
        trained with a different one is not used.

    Returns:
      The checkpoint, with the newer steps that were rejected and why.

    Raises:
      CheckpointError: `requested` differs from the run's configuration, or no step is usable.
    """
    check_holds_checkpoints(run_dir)
    directory = (Path(run_dir) / CHECKPOINT_DIR).absolute()
    for attempt in range(_LISTING_ATTEMPTS):
        try:
            return _restore_newest_usable(directory, abstract_state, requested)
        except FileNotFoundError:
            # A live run's rotation removed a step while orbax listed them; list them again.
            if attempt == _LISTING_ATTEMPTS - 1:
                raise


def _restore_newest_usable(
    directory: Path, abstract_state: Callable[[TrainConfig], Any], requested: TrainConfig | None
) -> Checkpoint:
    rejected: list[tuple[int, str]] = []
    with ocp.CheckpointManager(directory, options=_READ_ONLY) as manager:
        for step in sorted(manager.all_steps(), reverse=True):
            try:
                checkpoint = _restore_step(manager, step, abstract_state, requested)
            except (CheckpointError, ExecutorLoadError):
                raise  # The run's, not the step's: every step would fail the same way.
            except Exception as error:  # noqa: BLE001 - whatever fails to read, the step is unusable.
                if (directory / str(step)).exists():
                    rejected.append((step, f"{type(error).__name__}: {first_line(error)}"))
                # Else a live run's rotation removed it while it was read: not a fault of the step.
                continue
            return dataclasses.replace(checkpoint, rejected=tuple(rejected))
    if not rejected:
        raise CheckpointError(f"{directory} holds no checkpoint yet: its run is still starting, or stopped before its first "
                              "checkpoint (then start it again with the command that made it).")
    raise NoUsableCheckpoint(directory, "; ".join(f"step {step}: {reason}" for step, reason in rejected))


def has_checkpoint(run_dir: Path, after: int = -1) -> bool:
    """Whether the run folder holds a complete checkpoint of an update past `after` (orbax renames a step into place when it is)."""
    directory = Path(run_dir) / CHECKPOINT_DIR
    return directory.is_dir() and any(path.name.isdigit() and int(path.name) > after for path in directory.iterdir())


def set_aside(run_dir: Path, steps: list[int]) -> list[Path]:
    """Moves rejected steps out of `checkpoints/` into `rejected_checkpoints/`; returns their new paths.

    A resumed run saves those steps again, so they must not stay where orbax looks for steps.
    """
    run_dir = Path(run_dir)
    moved = []
    for step in steps:
        target = run_dir / SET_ASIDE_DIR / f"{step}-{time.strftime('%Y%m%d-%H%M%S')}"
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(run_dir / CHECKPOINT_DIR / str(step)), str(target))
        moved.append(target)
    return moved
