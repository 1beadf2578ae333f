"""A pretrained executor on disk: an orbax `checkpoint/` of its variables and a `manifest.json`.

`save_executor` writes both, `restore_executor` reads an Executor's variables back (checked
against the manifest's checksum), and `load_executor` gives the agent its frozen processor.
The shipped executors lie under `default_executor_root()`; a failure to read one is an
`ExecutorLoadError` whose message names the command that rebuilds it.
"""

from __future__ import annotations

import hashlib
import importlib.resources
import json
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from cnap_jax.executors import SHIPPED_EXECUTORS, pretrain_command
from cnap_jax.failures import signals_held_back
from cnap_jax.gnn_executor.processor import init_executor, processor_params_of

MANIFEST_FILE = "manifest.json"
CHECKPOINT_DIR = "checkpoint"


class ExecutorLoadError(RuntimeError):
    """A pretrained executor is missing or unreadable; the message says how to rebuild it."""


def default_executor_root() -> Path:
    """The package's directory of shipped executors, ``cnap_jax/executors``."""
    return Path(str(importlib.resources.files("cnap_jax") / "executors"))


def params_sha256(params: Any) -> str:
    """A checksum of a parameter tree: its paths, shapes, dtypes and values."""
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        array = np.asarray(leaf)
        digest.update(f"{jax.tree_util.keystr(path)}:{array.shape}:{array.dtype}".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def executor_files(directory: Path) -> list[str]:
    """What of an executor's files `directory` holds, readable or not: `checkpoint/` and `manifest.json`, as named in messages."""
    return [name for name, path in ((f"{CHECKPOINT_DIR}/", CHECKPOINT_DIR), (MANIFEST_FILE, MANIFEST_FILE)) if (directory / path).exists()]


def save_executor(directory: Path, executor_params: Any, manifest: dict) -> dict:
    """Writes an orbax checkpoint of the Executor's variables and a JSON manifest, replacing both at once.

    Both are written beside the old ones first and then renamed into place with
    Ctrl-C and SIGTERM held back (`signals_held_back`), so that a save stopped
    midway leaves the old executor whole (only SIGKILL, or a failed rename, between the renames can part them).

    Args:
      directory: where to write ``checkpoint/`` and ``manifest.json`` (replaced).
      executor_params: the Executor's variables ``{"params": ...}``.
      manifest: JSON-serializable facts about the executor; must hold ``hidden``.

    Returns:
      The manifest as written, with the parameters' checksum added.
    """
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    checkpoint, manifest_path = directory / CHECKPOINT_DIR, directory / MANIFEST_FILE
    new_checkpoint, new_manifest = checkpoint.with_name(CHECKPOINT_DIR + ".new"), manifest_path.with_name(MANIFEST_FILE + ".new")
    old_checkpoint = checkpoint.with_name(CHECKPOINT_DIR + ".old")
    for leftover in (new_checkpoint, old_checkpoint):  # From a save that was killed.
        shutil.rmtree(leftover, ignore_errors=True)
    manifest = {**manifest, "params_sha256": params_sha256(executor_params)}
    params = jax.tree_util.tree_map(np.asarray, executor_params)
    with ocp.StandardCheckpointer() as checkpointer:
        checkpointer.save(new_checkpoint, params)
    new_manifest.write_text(json.dumps(manifest, indent=2) + "\n")
    with signals_held_back():
        if checkpoint.exists():
            checkpoint.rename(old_checkpoint)
        new_checkpoint.rename(checkpoint)
        new_manifest.replace(manifest_path)
        shutil.rmtree(old_checkpoint, ignore_errors=True)  # Here: a signal held back arrives at the block's end.
    return manifest


def restore_executor(name: str, root: Path | None = None) -> tuple[Any, dict]:
    """Loads a pretrained Executor's variables and manifest.

    Args:
      name: the executor's directory under ``root``: a name in
        ``cnap_jax.executors.SHIPPED_EXECUTORS`` for the shipped ones.
      root: the directory holding executors; the package's own if None.

    Returns:
      (executor_params, manifest): the Executor's variables and the manifest dict.

    Raises:
      ExecutorLoadError: the files are missing, unreadable or fail their checksum.
    """
    directory = (default_executor_root() if root is None else Path(root)).absolute() / name
    manifest: Any = None  # What manifest.json holds, once read.

    def rebuild() -> str:
        """The command that rebuilds it where it is read from: the shipped one's, the one its manifest records, or a template."""
        if name in SHIPPED_EXECUTORS:
            command = pretrain_command(name)
        elif isinstance(manifest, dict) and isinstance(manifest.get("command"), str):
            command = manifest["command"]
        else:
            command = f"python -m cnap_jax.pretrain --graph {'|'.join(SHIPPED_EXECUTORS)}"
        # --out last, so that it wins over an --out of the recorded command; --replace where files are (pretrain keeps them without it).
        return f"{command} --out {directory}" + (" --replace" if executor_files(directory) else "")

    try:
        manifest = json.loads((directory / MANIFEST_FILE).read_text())
        hidden = manifest["hidden"]
        abstract = jax.eval_shape(lambda: init_executor(jax.random.key(0), hidden))
        with ocp.StandardCheckpointer() as checkpointer:
            params = checkpointer.restore(directory / CHECKPOINT_DIR, abstract)
    except Exception as error:  # noqa: BLE001 - every failure means the same: rebuild.
        raise ExecutorLoadError(
            f"The pretrained executor {name!r} in {directory} is missing or corrupt "
            f"({type(error).__name__}: {error}); rebuild it with `{rebuild()}`."
        ) from error
    if params_sha256(params) != manifest.get("params_sha256"):
        raise ExecutorLoadError(
            f"The pretrained executor {name!r} in {directory} does not match the checksum "
            f"in its manifest; rebuild it with `{rebuild()}`."
        )
    return params, manifest


def load_executor(name: str, root: Path | None = None) -> tuple[Any, dict]:
    """Loads a pretrained processor for the agent.

    Args:
      name: a name in ``cnap_jax.executors.SHIPPED_EXECUTORS`` (or another executor under ``root``).
      root: the directory holding executors; the package's own if None.

    Returns:
      (processor_params, manifest): the ``{"params": ...}`` of
      ``Processor(hidden=manifest["hidden"])`` and the manifest dict (graph type,
      sizes, training steps, metrics, versions).

    Raises:
      ExecutorLoadError: the files are missing, unreadable or corrupt.
    """
    executor_params, manifest = restore_executor(name, root)
    return processor_params_of(executor_params), manifest
