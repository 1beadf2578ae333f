"""`cnap_jax.runs.folder.RunFolder`: what it writes reads back, and the lock file alone is not a run."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from cnap_jax.agents.factory import executor_checksum
from cnap_jax.config import preset
from cnap_jax.progress import PhaseSeconds
from cnap_jax.runs.folder import RunFolder
from cnap_jax.runs.run_lock import LOCK_FILE
from cnap_jax.runs.trained import check_executor_unchanged, trainer_for
from cnap_jax.training.checkpoints import CheckpointError


def test_config_and_processes_read_back_as_written(tmp_path):
    folder = RunFolder(tmp_path / "run")
    assert folder.read_processes() == [], "a folder from before processes.jsonl has no processes"
    folder.create()
    config = preset("mountaincar")
    folder.write_config(config)
    assert folder.read_config() == config
    assert not list(folder.path.glob("*.tmp")), "the atomic write leaves no temporary file"
    folder.record_process(0)
    folder.record_process(6)
    processes = folder.read_processes()
    assert [process["resumed_at_update"] for process in processes] == [0, 6]
    assert all(process["device"] == jax.devices()[0].device_kind for process in processes)
    assert list(processes[0]) == ["resumed_at_update", "jax", "device", "code", "started"]
    folder.record_process_seconds(PhaseSeconds(running={"initialize": 0.0, "train": 12.345}, compile_seconds=3.0, cache_hits=1))
    first, last = folder.read_processes()
    assert first == processes[0], "only this process's line, the last, changes"
    assert last == {**processes[1], "seconds": {"compile": 3.0, "initialize": 0.0, "train": 12.3}, "cache_hits": 1}


def test_a_half_written_process_line_is_passed_over_and_a_damaged_one_named(tmp_path):
    folder = RunFolder(tmp_path)
    folder.record_process(0)
    with folder.processes_path.open("a") as processes:
        processes.write('{"resumed_at_upd')  # A process killed while appending its line, as runs before this check did.
    assert [process["resumed_at_update"] for process in folder.read_processes()] == [0]
    folder.record_process(4)
    assert [process["resumed_at_update"] for process in folder.read_processes()] == [0, 4], "the next process's line is whole"
    folder.processes_path.write_text(folder.processes_path.read_text().replace('{"resumed_at_update": 4', '{"resumed_at_update: 4', 1))
    with pytest.raises(CheckpointError, match=r"processes.jsonl line 2 is not a JSON object \(.*\); mend or delete that line"):
        folder.read_processes()
    folder.processes_path.write_text("5\n")
    with pytest.raises(CheckpointError, match=r"processes.jsonl line 1 is not a JSON object \(int, not an object\)"):
        folder.read_processes()


@pytest.mark.parametrize("lanes", [{}, {"uniform": np.array([0, 1]), "reuse_policy": np.array([2, 3])}], ids=["one-run", "lanes"])
def test_eval_json_summarizes_every_mode_and_lane(tmp_path, lanes):
    folder = RunFolder(tmp_path)
    assert folder.read_eval() == {} and not folder.is_evaluated()
    returns = {"greedy": np.arange(8.0).reshape(4, 2), "sampled": np.ones((4, 2))}
    folder.write_eval(returns, lanes, train_seconds=1.5, resumed_at_update=4)
    evaluation = json.loads(folder.eval_path.read_text())
    assert folder.is_evaluated() and folder.read_eval() == evaluation
    assert list(evaluation) == ["greedy", "sampled", *(["lanes"] if lanes else []), "train_seconds", "resumed_at_update", "jax", "device", "code"]
    assert evaluation["greedy"] == {"mean": 3.5, "std": pytest.approx(np.arange(8.0).std()), "std_over_seeds": pytest.approx(np.std([0.5, 2.5, 4.5, 6.5])), "episodes": 8}
    if lanes:
        assert evaluation["lanes"]["reuse_policy"]["greedy"]["mean"] == 5.5
    assert (evaluation["train_seconds"], evaluation["resumed_at_update"]) == (1.5, 4)


def test_a_folder_with_only_its_lock_holds_no_files(tmp_path):
    folder = RunFolder(tmp_path / "run")
    assert not folder.holds_files() and not folder.has_checkpoint()
    with folder.lock():
        assert (folder.path / LOCK_FILE).exists() and not folder.holds_files()
        folder.metrics_path.write_text("seed,update\n")
        assert folder.holds_files()
    folder.remove()
    assert not folder.path.exists()


def test_final_params_read_back_as_exported(tmp_path):
    folder = RunFolder(tmp_path)
    params, obs_stats = {"dense": np.arange(6.0, dtype=np.float32).reshape(2, 3)}, {"mean": np.zeros((2, 4), np.float32)}
    folder.export_params(params, obs_stats)
    abstract = jax.tree.map(lambda leaf: jax.ShapeDtypeStruct(leaf.shape, leaf.dtype), (params, obs_stats))
    restored_params, restored_obs_stats = folder.read_params(*abstract)
    np.testing.assert_array_equal(restored_params["dense"], params["dense"])
    np.testing.assert_array_equal(restored_obs_stats["mean"], obs_stats["mean"])


def test_a_run_refuses_an_executor_other_than_the_one_it_trained_with(tmp_path):
    folder = RunFolder(tmp_path)
    config = preset("mountaincar")
    folder.write_config(dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="cnap")))
    folder.record_process(0)
    check_executor_unchanged(folder)  # A run from before the checksum was recorded passes.
    folder.record_process(4, "a" * 64)
    folder.record_process(8, "b" * 64)
    assert folder.trained_executor_sha256() == "a" * 64, "the first recorded checksum is the run's"
    with pytest.raises(CheckpointError, match=r"was trained with another executor than its config's \(erdos_renyi\) holds now "
                                              r"\(checksum aaaaaaaaaaaa\.\.\., now [0-9a-f]{12}\.\.\.\); put that executor back"):
        check_executor_unchanged(folder)
    folder.processes_path.unlink()
    folder.record_process(0, executor_checksum(trainer_for(folder.read_config()).agent))
    check_executor_unchanged(folder)
