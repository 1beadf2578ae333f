"""`python -m cnap_jax.pretrain`: pretrains a value-iteration executor, measures it on held-out MDPs and saves it.

The training and the measures are `cnap_jax.gnn_executor.imitation`. The output folder is
checked before training, so that a folder that cannot be written costs no training, and an
executor already there (runs name their executor by its folder), or another program's
`checkpoint/` or `manifest.json`, is not replaced without `--replace`. A pretraining that
diverges saves nothing. An expected failure ends in one sentence (`cnap_jax.failures`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import Annotated, NoReturn

import flax
import jax
import numpy as np
import tyro

from cnap_jax.config import ConfigError
from cnap_jax.failures import (
    Terminated,
    check_writable_folder,
    exit_process,
    quiet_library_noise,
    report,
    sigterm_raises,
    stopped_by,
)
from cnap_jax.gnn_executor.imitation import HELD_OUT_KEY, PretrainConfig, evaluate, held_out_graphs, summarize, train
from cnap_jax.gnn_executor.storage import MANIFEST_FILE, ExecutorLoadError, executor_files, restore_executor, save_executor


class Diverged(RuntimeError):
    """The executor's parameters or training loss became NaN or infinite; nothing is saved."""


def main(config: PretrainConfig) -> dict:
    """Trains, evaluates and saves an executor; prints the wall time; returns the manifest."""
    start, start_cpu = time.perf_counter(), time.process_time()
    params, losses = train(config)
    train_seconds = time.perf_counter() - start
    if not (math.isfinite(losses[-1]) and all(bool(np.isfinite(leaf).all()) for leaf in jax.tree.leaves(params))):
        raise Diverged(f"the pretraining diverged (last mean loss {losses[-1]:.4g}), so nothing was saved to {config.out_dir}; "
                       "lower --learning-rate or --input-noise.")
    metrics = summarize(evaluate(params, held_out_graphs(config), config.vi_steps, config.vi_tolerance))
    manifest = {
        "graph_type": config.graph,
        "num_states": config.states,
        "num_actions": config.actions,
        "hidden": config.hidden,
        "train_steps": config.train_steps,
        "config": {
            field.name: str(value) if isinstance(value, Path) else value
            for field in dataclasses.fields(config)
            for value in [getattr(config, field.name)]
        },
        "held_out": {
            "graphs": f"{config.eval_graphs} x {config.states} states x {config.actions} actions",
            "key": HELD_OUT_KEY.format(seed=config.seed),
            "metrics": metrics,
        },
        "train_losses": [float(f"{loss:.4g}") for loss in losses],
        "train_seconds": round(train_seconds, 1),
        "wall_seconds": round(time.perf_counter() - start, 1),
        "device": jax.devices()[0].device_kind,
        "jax_version": jax.__version__,
        "flax_version": flax.__version__,
        "python_version": platform.python_version(),
        "command": pretrain_command_of(config),
    }
    manifest = save_executor(config.out_dir, params, manifest)
    wall_seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - start_cpu
    print(f"held-out metrics ({manifest['held_out']['graphs']}): {json.dumps(metrics)}")
    # Absolute: a relative --out could read as a shipped executor's name, or from another folder.
    print(f"wrote {config.out_dir}; train with it: python -m cnap_jax.train --env ENV --agent cnap --executor {config.out_dir.absolute()}")
    print(f"pretraining wall time: {wall_seconds:.1f} s (training {train_seconds:.1f} s; CPU time {cpu_seconds:.1f} s)")
    return manifest


def pretrain_command_of(config: PretrainConfig) -> str:
    """The `python -m cnap_jax.pretrain` command that trains `config`: --graph, then the flags of the fields away from their defaults, --out aside.

    Built from the settings, not from `sys.argv`, so that a pretraining started from Python records it too.
    """
    defaults = PretrainConfig()
    flags = ["--graph", config.graph] + [
        part for field in dataclasses.fields(config)
        if field.name not in ("graph", "out") and getattr(config, field.name) != getattr(defaults, field.name)
        for part in (f"--{field.name.replace('_', '-')}", str(getattr(config, field.name)))
    ]
    return shlex.join(["python", "-m", "cnap_jax.pretrain", *flags])


def check_output_folder(directory: Path) -> None:
    """Raises ConfigError if `directory` holds what saving an executor there would replace: an executor that loads,
    or a `checkpoint/` or `manifest.json` that does not read as one (another program's files, or a damaged executor)."""
    try:
        restore_executor(directory.name, directory.parent)
    except ExecutorLoadError:
        if held := executor_files(directory):
            raise ConfigError(f"{directory} holds {' and '.join(held)}, which do not read as an executor and would be overwritten "
                              "by saving one there; choose another --out, or pass --replace to overwrite them.") from None
        return
    raise ConfigError(f"{directory} already holds an executor, which the runs trained with it read; "
                      "choose another --out, or pass --replace (those runs will then refuse to resume or evaluate).")


@dataclasses.dataclass(frozen=True)
class PretrainArgs:
    """Pretrain a value-iteration executor, measure it on held-out MDPs and save it."""

    config: Annotated[PretrainConfig, tyro.conf.arg(name="")]
    """The pretraining's settings, whose flags stand at the top level."""
    replace: bool = False
    """Replace the executor in the output folder, or its damaged files (the runs trained with it would then be refused by --resume and evaluate); without it, a folder holding `checkpoint/` or `manifest.json` is refused before training."""


def _manifest_text(directory: Path) -> str | None:
    """The text of the executor manifest in `directory`, None if it has none; save_executor writes it last."""
    try:
        return (directory / MANIFEST_FILE).read_text()
    except (OSError, ValueError):  # No such file, or none that reads as text.
        return None


def command(argv: list[str] | None = None) -> int:
    """The `cnap-pretrain` command: `main` with the settings of the command line; returns the exit code."""
    try:
        args = tyro.cli(PretrainArgs, args=argv, prog="python -m cnap_jax.pretrain")
    except ConfigError as error:  # PretrainConfig checks its values as tyro builds it.
        print(f"error: {error}", file=sys.stderr)
        return 2
    config = args.config
    manifest_before = _manifest_text(config.out_dir)
    with quiet_library_noise(), sigterm_raises():
        try:
            check_writable_folder(config.out_dir)
            if not args.replace:
                check_output_folder(config.out_dir)
            main(config)
        except ConfigError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
        except Diverged as error:  # Exit 3, as for a training run's non-finite loss.
            print(f"error: {error}", file=sys.stderr)
            return 3
        except (KeyboardInterrupt, Terminated) as stop:
            # A signal held back by save_executor's renames arrives once the new executor is in place.
            stopped, exit_code = stopped_by(stop)
            if _manifest_text(config.out_dir) != manifest_before:
                print(f"{stopped} after the executor was saved to {config.out_dir}.", file=sys.stderr)
            else:
                kept = " (the executor there is unchanged)" if manifest_before is not None else ""
                print(f"{stopped}; no executor was saved to {config.out_dir}{kept}.", file=sys.stderr)
            return exit_code
        except Exception as error:  # noqa: BLE001 - report() re-raises what it cannot put in a sentence.
            return report(error, debug=False)
    return 0


def run() -> NoReturn:
    """The `cnap-pretrain` command: `command` on the command line's arguments, then the process ends with its exit code."""
    exit_process(command())


if __name__ == "__main__":
    run()
