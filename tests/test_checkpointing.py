import dataclasses
import json
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import tyro

from cnap_jax.cli import TrainArgs, config_from_args, main
from cnap_jax.config import ENVS, PRESETS, preset
from cnap_jax.runs.run_folder import abstract_train_state, train_keys
from cnap_jax.runs.run_lock import LOCK_FILE
from cnap_jax.runs.training_run import train_run
from cnap_jax.training.checkpoints import (
    CheckpointError,
    CheckpointSettings,
    config_from_json,
    config_to_json,
    restore_latest,
)
from cnap_jax.training.chunked import NonFiniteError, find_non_finite
from cnap_jax.training.loop import make_train
from cnap_jax.training.stopping import TIME_LIMIT_EXIT_CODE
from tiny_runs import (
    NUM_UPDATES,
    TINY_ARGS,
    assert_trees_equal,
    final_state,
    problem_lines,
    reference_run,
    saved_steps,
    xla_cache_env,
)


def folder_snapshot(path):
    """Every file under path with its bytes, but the lock file that a refused process leaves empty."""
    return {
        str(file.relative_to(path)): file.read_bytes()
        for file in sorted(path.rglob("*"))
        if file.is_file() and file.name != LOCK_FILE
    }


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


def test_checkpoints_keep_the_last_k_with_config(tmp_path_factory):
    reference = reference_run(tmp_path_factory)
    run_dir = reference.run_dir
    assert saved_steps(run_dir) == [NUM_UPDATES - 4, NUM_UPDATES - 2, NUM_UPDATES]
    checkpoint = restore_latest(run_dir, abstract_train_state)
    assert checkpoint.step == NUM_UPDATES and checkpoint.rejected == ()
    assert_trees_equal(reference.states, checkpoint.state)
    assert checkpoint.settings == CheckpointSettings(every=2, keep=3)
    assert checkpoint.config == config_from_json(json.loads((run_dir / "config.json").read_text()))
    np.testing.assert_array_equal(checkpoint.state.update, [NUM_UPDATES, NUM_UPDATES])


@pytest.mark.parametrize(
    "signal_number, exit_code",
    [
        (signal.SIGKILL, -signal.SIGKILL),
        (signal.SIGTERM, 128 + signal.SIGTERM),
        pytest.param(signal.SIGINT, 128 + signal.SIGINT, marks=pytest.mark.slow),  # SIGTERM's path, another exit code.
    ],
    ids=["SIGKILL", "SIGTERM", "SIGINT"],
)
def test_a_signal_then_resume_equals_uninterrupted_run(tmp_path, tmp_path_factory, signal_number, exit_code):
    reference = reference_run(tmp_path_factory).run_dir
    run_dir = tmp_path / "run"
    env = xla_cache_env(tmp_path_factory.getbasetemp() / "xla_cache")
    log = (tmp_path / "killed.log").open("w")
    process = subprocess.Popen(
        [sys.executable, "-m", "cnap_jax.train", *TINY_ARGS, "--out", str(tmp_path), "--name", "run"],
        env=env, stdout=log, stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 300
    # Signal as soon as a checkpoint after some training exists (update 0 is saved before any).
    while not [step for step in saved_steps(run_dir) if step > 0]:
        assert process.poll() is None, (tmp_path / "killed.log").read_text()
        assert time.monotonic() < deadline, "no checkpoint within 300 s"
        time.sleep(0.01)
    process.send_signal(signal_number)
    assert process.wait() == exit_code
    stopped_at = max(saved_steps(run_dir))
    assert 0 < stopped_at < NUM_UPDATES, "the run was not interrupted in the middle"
    if signal_number != signal.SIGKILL:
        last_line = (tmp_path / "killed.log").read_text().splitlines()[-1]
        assert last_line == (
            f"stopped by {signal.Signals(signal_number).name} after update {stopped_at} of {NUM_UPDATES}; checkpoint "
            f"{run_dir / 'checkpoints' / str(stopped_at)} saved. Continue with: python -m cnap_jax.train --resume {run_dir}"
        )
        assert not list((run_dir / "checkpoints").glob("*.orbax-checkpoint-tmp*")), "a half-written checkpoint"

    resumed = subprocess.run(
        [sys.executable, "-m", "cnap_jax.train", "--resume", str(run_dir)],
        env=env, capture_output=True, text=True, timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {run_dir} from checkpoint {stopped_at} " in resumed.stdout

    assert_trees_equal(final_state(reference), final_state(run_dir))
    assert (run_dir / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    evaluation = lambda folder: {mode: json.loads((folder / "eval.json").read_text())[mode] for mode in ("greedy", "sampled")}  # noqa: E731
    assert evaluation(run_dir) == evaluation(reference)


def test_a_time_limit_stops_with_a_checkpoint_and_the_resumed_run_equals_an_uninterrupted_one(tmp_path, tmp_path_factory, capsys):
    reference = reference_run(tmp_path_factory).run_dir
    run_dir = tmp_path / "run"
    capsys.readouterr()
    assert main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run", "--time-limit", "0"]) == TIME_LIMIT_EXIT_CODE
    assert capsys.readouterr().err.splitlines()[-1].startswith(f"stopped by the time limit after update 0 of {NUM_UPDATES}; ")
    assert saved_steps(run_dir) == [0]
    assert main(["--resume", str(run_dir)]) == 0
    assert_trees_equal(final_state(reference), final_state(run_dir))
    assert (run_dir / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


def test_corrupt_and_partial_checkpoints_fall_back_and_resume(tmp_path, tmp_path_factory, capfd):
    reference = reference_run(tmp_path_factory).run_dir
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
    assert (run_dir / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    # Nothing written is lost: the rejected steps were moved aside, byte for byte.
    set_aside = {path.name.split("-")[0]: path for path in (run_dir / "rejected_checkpoints").iterdir()}
    for step, contents in damaged_steps.items():
        assert folder_snapshot(set_aside[str(step)]) == contents


def test_no_usable_checkpoint_stops_and_changes_nothing(tmp_path, tmp_path_factory, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run(tmp_path_factory).run_dir, run_dir)
    for step in saved_steps(run_dir):
        (run_dir / "checkpoints" / str(step) / "meta" / "metadata").write_text('{"update": ')
    before = folder_snapshot(run_dir)
    capsys.readouterr()
    assert main(["--resume", str(run_dir)]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: no usable checkpoint in ")
    assert all(f"step {step}: JSONDecodeError" in error for step in saved_steps(run_dir))
    assert folder_snapshot(run_dir) == before


def test_resuming_a_finished_run_says_so_and_changes_nothing(tmp_path, tmp_path_factory, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run(tmp_path_factory).run_dir, run_dir)
    before = folder_snapshot(run_dir)
    capsys.readouterr()
    assert main(["--resume", str(run_dir)]) == 0
    assert capsys.readouterr().out.endswith(
        f"{run_dir} has finished all {NUM_UPDATES} updates and its eval.json is left as it is; evaluate it again with: "
        f"python -m cnap_jax.evaluate {run_dir} --episodes 5\n"
    )
    assert folder_snapshot(run_dir) == before


def test_resume_with_another_config_stops_and_changes_nothing(tmp_path, tmp_path_factory, capsys):
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run(tmp_path_factory).run_dir, run_dir)
    before = folder_snapshot(run_dir)
    other = [*TINY_ARGS[:TINY_ARGS.index("--num-envs")], "--num-envs", "4", *TINY_ARGS[TINY_ARGS.index("--num-envs") + 2:]]
    capsys.readouterr()
    assert main([*other, "--resume", str(run_dir)]) == 2
    error = capsys.readouterr().err
    assert "another configuration" in error and "ppo.num_envs (saved 2, requested 4)" in error
    assert folder_snapshot(run_dir) == before


def poisoned_from(gradient_step: int) -> optax.GradientTransformation:
    """Turns every parameter update into NaN from the given gradient step (0-based) on."""

    def update(updates, count, params=None):
        scale = jnp.where(count >= gradient_step, jnp.nan, 1.0)
        return jax.tree.map(lambda u: u * scale, updates), count + 1

    return optax.GradientTransformation(lambda params: jnp.zeros((), jnp.int32), update)


@pytest.mark.parametrize(
    "gradient_step, expected",
    [
        # 2 gradient steps per update and 1 update per chunk: step 12 is the first of update 7, so
        # its second minibatch's loss and gradients are NaN; step 13 is its last, so only the
        # parameters are.
        (12, ("non-finite loss/", "loss/total", "loss/grad_norm", "at update 7 (seed 0, 1)")),
        pytest.param(
            13,
            ("non-finite parameters ['params']", "['encoder']['Dense_0']['kernel']", "after update 7 (seed 0, 1)"),
            marks=pytest.mark.slow,  # find_non_finite's unit test covers the message in the default suite.
        ),
    ],
)
def test_nan_guard_stops_at_the_update_and_keeps_the_last_good_checkpoint(tmp_path, gradient_step, expected):
    config = config_from_args(tyro.cli(TrainArgs, args=TINY_ARGS))
    trainer = make_train(config)
    trainer = dataclasses.replace(trainer, optimizer=optax.chain(trainer.optimizer, poisoned_from(gradient_step)))
    run_dir = tmp_path / "run"
    with pytest.raises(NonFiniteError) as error:
        train_run(trainer, run_dir, CheckpointSettings(every=2, keep=3))
    message = str(error.value)
    assert message.startswith(expected[0]) and all(part in message for part in expected[1:]), message
    assert f"The last good checkpoint {run_dir / 'checkpoints' / '6'} is left in place." in message

    assert saved_steps(run_dir) == [2, 4, 6]
    checkpoint = restore_latest(run_dir, lambda config: jax.eval_shape(jax.vmap(trainer.init), train_keys(config)))
    assert checkpoint.step == 6
    assert all(np.isfinite(leaf).all() for leaf in jax.tree.leaves(checkpoint.state.params))
    assert not (run_dir / "eval.json").exists()


def test_find_non_finite_names_parameters_after_the_chunk():
    metrics = {"loss/total": np.ones((2, 3)), "train/episode_return": np.full((2, 3), np.nan)}
    params_finite = {"encoder": {"kernel": np.array([True, False]), "bias": np.array([True, True])}}
    assert find_non_finite(metrics, params_finite, 4) == "non-finite parameters ['encoder']['kernel'] after update 6 (seed 1)"
    metrics["loss/grad_norm"] = np.array([[1.0, np.inf, np.nan], [1.0, 1.0, 1.0]])
    assert find_non_finite(metrics, params_finite, 4) == "non-finite loss/grad_norm at update 5 (seed 0)"
    all_finite = jax.tree.map(lambda leaf: np.ones_like(leaf), params_finite)
    metrics["loss/grad_norm"] = np.ones((2, 3))
    assert find_non_finite(metrics, all_finite, 4) is None


@pytest.mark.slow  # About 2 minutes on a 2-core CPU.
def test_cli_finishes_on_humanoid_with_two_seeds(tmp_path):
    """Seed-vmapped MJX programs once hung on the 2-core CPU at their first host copy; the
    cause was the batched QR of the orthogonal initializer (`cnap_jax.networks.orthogonal`)."""
    command = [
        sys.executable, "-m", "cnap_jax.train", "--env", "humanoid", "--preset", "paper", "--seeds", "2",
        "--num-envs", "32", "--unroll-length", "4", "--epochs", "1", "--minibatches", "2", "--total-steps", "256",
        "--episode-length", "20", "--eval-episodes", "1", "--out", str(tmp_path), "--name", "humanoid",
    ]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert json.loads((tmp_path / "humanoid" / "eval.json").read_text())["greedy"]["episodes"] == 2
