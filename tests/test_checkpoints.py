"""Checkpoints: config.json's round trip, the last K kept, corrupt and partial ones passed over and set aside, refusals that change nothing."""

import json
import re
import shutil
import warnings

import jax
import numpy as np
import pytest

from cnap_jax.cli import main
from cnap_jax.config import ENVS, PRESETS, preset
from cnap_jax.gnn_executor.storage import ExecutorLoadError
from cnap_jax.runs.trained import abstract_train_state, load_policy, load_run
from cnap_jax.training import checkpoints
from cnap_jax.training.checkpoints import (
    CheckpointError,
    CheckpointSettings,
    config_from_json,
    config_to_json,
    restore_latest,
)
from tiny_runs import (
    NUM_UPDATES,
    TINY_ARGS,
    assert_trees_equal,
    final_state,
    folder_snapshot,
    problem_lines,
    saved_steps,
)


def largest_data_file(step_dir):
    return max((file for file in (step_dir / "state").rglob("*") if file.is_file()), key=lambda file: file.stat().st_size)


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", PRESETS)
def test_config_json_round_trip(env, name):
    config = preset(env, name)
    assert config_from_json(json.loads(json.dumps(config_to_json(config)))) == config


def test_config_from_json_rejects_unknown_fields():
    data = config_to_json(preset("mountaincar"))
    data["ppo"]["warp_drive"] = True
    with pytest.raises(CheckpointError, match="warp_drive"):
        config_from_json(data)


@pytest.mark.parametrize("value, field", [("1", "num_seeds"), (None, "gamma"), (["a", 1], "lane_samplers"), (True, "num_envs")])
def test_config_from_json_rejects_values_of_another_type(value, field):
    data = config_to_json(preset("mountaincar"))
    section = next(part for part in (data, data["ppo"], data["agent"]) if field in part)
    section[field] = value
    with pytest.raises(CheckpointError, match=re.escape(f"the saved configuration's {field} is {value!r}, not of its type")):
        config_from_json(data)


def test_checkpoints_keep_the_last_k_with_config(reference_run):
    reference = reference_run
    run_dir = reference.run_dir
    assert saved_steps(run_dir) == [NUM_UPDATES - 4, NUM_UPDATES - 2, NUM_UPDATES]
    checkpoint = restore_latest(run_dir, abstract_train_state)
    assert checkpoint.step == NUM_UPDATES and checkpoint.rejected == ()
    assert_trees_equal(reference.states, checkpoint.state)
    assert checkpoint.settings == CheckpointSettings(every=2, keep=3)
    assert checkpoint.config == config_from_json(json.loads((run_dir / "config.json").read_text()))
    np.testing.assert_array_equal(checkpoint.state.update, [NUM_UPDATES, NUM_UPDATES])


def test_corrupt_and_partial_checkpoints_fall_back_and_resume(tmp_path, reference_run, capfd):
    reference = reference_run.run_dir
    run_dir = tmp_path / "run"
    shutil.copytree(reference, run_dir)
    newest, second, good = NUM_UPDATES, NUM_UPDATES - 2, NUM_UPDATES - 4
    # Corrupt: flipped bytes that still read, caught by the checksum. Partial: a file missing.
    data_file = largest_data_file(run_dir / "checkpoints" / str(newest))
    damaged = bytearray(data_file.read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF
    data_file.write_bytes(bytes(damaged))
    largest_data_file(run_dir / "checkpoints" / str(second)).unlink()
    damaged_steps = {step: folder_snapshot(run_dir / "checkpoints" / str(step)) for step in (newest, second)}

    checkpoint = restore_latest(run_dir, abstract_train_state)
    assert checkpoint.step == good
    assert [step for step, _ in checkpoint.rejected] == [newest, second]
    assert "checksum" in checkpoint.rejected[0][1]

    capfd.readouterr()
    assert main(["--resume", str(run_dir)]) == 0
    errors = problem_lines(capfd.readouterr().err)
    assert [line.split(" (")[0] for line in errors] == [f"warning: checkpoint {newest} is unusable", f"warning: checkpoint {second} is unusable"]
    assert_trees_equal(final_state(reference), final_state(run_dir))
    resumed_at = lambda folder: json.loads((folder / "eval.json").read_text())["resumed_at_update"]  # noqa: E731
    assert (resumed_at(reference), resumed_at(run_dir)) == (0, good)
    processes = [json.loads(line) for line in (run_dir / "processes.jsonl").read_text().splitlines()]
    assert [process["resumed_at_update"] for process in processes] == [0, good]
    assert processes[1]["device"] == jax.devices()[0].device_kind
    for process in processes:
        assert list(process["seconds"]) == ["compile", "initialize", "train", "evaluate"]
        assert process["seconds"]["compile"] > 0 and process["seconds"]["train"] > 0 and min(process["seconds"].values()) >= 0
    assert (run_dir / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    # Nothing written is lost: the rejected steps were moved aside, byte for byte.
    set_aside = {path.name.split("-")[0]: path for path in (run_dir / "rejected_checkpoints").iterdir()}
    for step, contents in damaged_steps.items():
        assert folder_snapshot(set_aside[str(step)]) == contents


def test_no_usable_checkpoint_stops_and_changes_nothing(tmp_path, reference_run, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    for step in saved_steps(run_dir):
        (run_dir / "checkpoints" / str(step) / "meta" / "metadata").write_text('{"update": ')
    before = folder_snapshot(run_dir)
    capsys.readouterr()
    assert main(["--resume", str(run_dir)]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: no usable checkpoint in ") and error.count("\n") == 1, "one line"
    assert all(f"step {step}: JSONDecodeError" in error for step in saved_steps(run_dir))
    assert error.endswith(f"; move {run_dir} aside and train the run again with the command that made it.\n")
    assert folder_snapshot(run_dir) == before


def test_resume_with_another_config_stops_and_changes_nothing(tmp_path, reference_run, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    before = folder_snapshot(run_dir)
    other = [*TINY_ARGS[:TINY_ARGS.index("--num-envs")], "--num-envs", "4", *TINY_ARGS[TINY_ARGS.index("--num-envs") + 2:]]
    capsys.readouterr()
    assert main([*other, "--resume", str(run_dir)]) == 2
    error = capsys.readouterr().err
    assert "another configuration" in error and "ppo.num_envs (saved 2, requested 4)" in error
    assert folder_snapshot(run_dir) == before


def test_reading_a_run_logs_no_read_only_notice(reference_run, caplog):
    restore_latest(reference_run.run_dir, abstract_train_state)
    assert not [record for record in caplog.records if "read only" in record.getMessage()]


def test_readers_pass_over_a_checkpoint_that_rotation_removes_while_it_is_read(tmp_path, reference_run, monkeypatch):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run.run_dir, run_dir)
    (run_dir / "eval.json").unlink()  # A live run: a finished one would be read from its params/.
    newest = max(int(path.name) for path in (run_dir / "checkpoints").iterdir())
    read = checkpoints._restore_step
    listed_once = []

    def listing_raced(*args):
        if not listed_once:
            listed_once.append(True)
            raise FileNotFoundError(f"{run_dir}/checkpoints/{newest - 6}")
        return listing(*args)

    def rotated_while_read(manager, step, *args):
        if step == newest:
            shutil.rmtree(run_dir / "checkpoints" / str(step))
        return read(manager, step, *args)

    listing = checkpoints._restore_newest_usable
    monkeypatch.setattr(checkpoints, "_restore_newest_usable", listing_raced)
    monkeypatch.setattr(checkpoints, "_restore_step", rotated_while_read)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # A removed step is not an unusable one.
        run = load_run(run_dir)
        load_policy(run_dir)
    assert run.step == newest - 2


def test_a_missing_executor_is_the_runs_failure_not_each_checkpoints(reference_run):
    def executor_gone(config):
        raise ExecutorLoadError("The pretrained executor 'mine' in /gone is missing or corrupt; rebuild it.")

    with pytest.raises(ExecutorLoadError, match="/gone is missing"):
        restore_latest(reference_run.run_dir, executor_gone)
