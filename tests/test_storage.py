"""An executor's files (`cnap_jax.gnn_executor.storage`): saved and read back, kept whole by a stopped save, and a damaged one named with the command that rebuilds it."""

import json
import os
import signal
from pathlib import Path

import jax
import numpy as np
import pytest

from cnap_jax.gnn_executor import storage as storage_module
from cnap_jax.gnn_executor.processor import init_executor, processor_params_of
from cnap_jax.gnn_executor.storage import ExecutorLoadError, load_executor, restore_executor, save_executor

HIDDEN = 8


def test_save_and_load_round_trip(tmp_path):
    params = init_executor(jax.random.key(8), HIDDEN)
    written = save_executor(tmp_path / "mine", params, {"hidden": HIDDEN, "graph_type": "erdos_renyi"})
    restored, manifest = restore_executor("mine", root=tmp_path)
    assert manifest == written == json.loads((tmp_path / "mine" / "manifest.json").read_text())
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored, params)
    processor, _ = load_executor("mine", root=tmp_path)
    jax.tree_util.tree_map(np.testing.assert_array_equal, processor, processor_params_of(params))


def test_a_save_stopped_midway_keeps_the_old_executor(tmp_path, monkeypatch):
    old, new = init_executor(jax.random.key(10), HIDDEN), init_executor(jax.random.key(11), HIDDEN)
    save_executor(tmp_path / "mine", old, {"hidden": HIDDEN, "version": "old"})
    real_save = storage_module.ocp.StandardCheckpointer.save

    def save_then_interrupt(checkpointer, path, params, **kwargs):
        real_save(checkpointer, path, params, **kwargs)
        raise KeyboardInterrupt  # Ctrl-C after the new checkpoint, before the manifest.

    monkeypatch.setattr(storage_module.ocp.StandardCheckpointer, "save", save_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        save_executor(tmp_path / "mine", new, {"hidden": HIDDEN, "version": "new"})
    restored, manifest = restore_executor("mine", root=tmp_path)
    assert manifest["version"] == "old"
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored, old)

    monkeypatch.setattr(storage_module.ocp.StandardCheckpointer, "save", real_save)
    save_executor(tmp_path / "mine", new, {"hidden": HIDDEN, "version": "new"})
    restored, manifest = restore_executor("mine", root=tmp_path)
    assert manifest["version"] == "new"
    jax.tree_util.tree_map(np.testing.assert_array_equal, restored, new)
    assert sorted(path.name for path in (tmp_path / "mine").iterdir()) == ["checkpoint", "manifest.json"]


def test_a_ctrl_c_during_the_renames_arrives_once_the_new_executor_is_in_place(tmp_path, monkeypatch):
    save_executor(tmp_path / "mine", init_executor(jax.random.key(12), HIDDEN), {"hidden": HIDDEN, "version": "old"})
    real_rename = Path.rename

    def rename_under_ctrl_c(path, target):
        if Path(target).name == "checkpoint":  # The new checkpoint moving into place.
            os.kill(os.getpid(), signal.SIGINT)
        return real_rename(path, target)

    monkeypatch.setattr(Path, "rename", rename_under_ctrl_c)
    previous_handler = signal.signal(signal.SIGINT, signal.default_int_handler)  # A child of pytest-xdist inherits it ignored.
    try:
        with pytest.raises(KeyboardInterrupt):
            save_executor(tmp_path / "mine", init_executor(jax.random.key(13), HIDDEN), {"hidden": HIDDEN, "version": "new"})
    finally:
        signal.signal(signal.SIGINT, previous_handler)
    assert restore_executor("mine", root=tmp_path)[1]["version"] == "new"
    assert sorted(path.name for path in (tmp_path / "mine").iterdir()) == ["checkpoint", "manifest.json"], "the old one is removed too"


def test_a_corrupt_shipped_executor_is_rebuilt_where_it_is_read(tmp_path, monkeypatch):
    monkeypatch.setattr(storage_module, "default_executor_root", lambda: tmp_path)
    with pytest.raises(ExecutorLoadError, match=f"--out {tmp_path / 'binary'}`"):
        load_executor("binary")


def test_missing_or_corrupt_executor_says_how_to_rebuild(tmp_path):
    rebuild_shipped = r"`python -m cnap_jax\.pretrain --graph erdos_renyi "
    with pytest.raises(ExecutorLoadError, match="missing or corrupt.*" + rebuild_shipped):
        load_executor("erdos_renyi", root=tmp_path)

    params = init_executor(jax.random.key(9), HIDDEN)
    save_executor(tmp_path / "tampered", params, {"hidden": HIDDEN})
    manifest_path = tmp_path / "tampered" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest_path.write_text(json.dumps({**manifest, "params_sha256": "0" * 64}))
    rebuild_other = r"`python -m cnap_jax\.pretrain --graph erdos_renyi\|binary\|cartpole_tree --out "
    with pytest.raises(ExecutorLoadError, match="checksum.*" + rebuild_other):
        load_executor("tampered", root=tmp_path)

    save_executor(tmp_path / "garbled", params, {"hidden": HIDDEN, "command": "python -m cnap_jax.pretrain --graph binary --hidden 8 --out x"})
    for path in (tmp_path / "garbled" / "checkpoint").rglob("*"):
        if path.is_file():
            path.write_bytes(b"not a checkpoint")
    rebuild_recorded = rf"`python -m cnap_jax\.pretrain --graph binary --hidden 8 --out x --out {tmp_path / 'garbled'} --replace`\.$"
    with pytest.raises(ExecutorLoadError, match="missing or corrupt.*" + rebuild_recorded):
        load_executor("garbled", root=tmp_path)
    (tmp_path / "garbled" / "manifest.json").write_text("[]")
    with pytest.raises(ExecutorLoadError, match="missing or corrupt.*" + rebuild_other):
        load_executor("garbled", root=tmp_path)
