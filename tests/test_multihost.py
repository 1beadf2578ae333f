"""A run of two processes (jax.distributed on this CPU, one device each) equals one process on two devices.

Every process computes, process 0 alone writes the run folder, and a stop asked for by one
process stops both at the same checkpoint, from which both resume (slow). A failure on one
process, or settings the processes disagree on, stop both in one sentence each.
"""

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tiny_runs import saved_steps

HOLD_RUN_FOLDER = Path(__file__).parent / "scripts" / "hold_run_folder.py"
TRAIN = ("-m", "cnap_jax.train")
FAIL_ON_ONE_PROCESS = str(Path(__file__).parent / "scripts" / "fail_on_one_process.py")

ARGS = [
    "--env", "mountaincar", "--seeds", "2", "--total-steps", "128", "--num-envs", "2", "--unroll-length", "16",
    "--minibatches", "2", "--epochs", "1", "--episode-length", "10", "--eval-episodes", "5", "--checkpoint-every", "2",
    "--devices", "0",
]


def free_port() -> int:
    """A TCP port of localhost that nothing listens on now: the coordinator's."""
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return probe.getsockname()[1]


def run_commands(commands: list[tuple[list[str], dict[str, str]]], log_dir: Path, timeout: float = 300) -> list[tuple[int, str]]:
    """Runs `python ARGS` for each (ARGS, environment) at once; their exit codes and outputs.

    Outputs go to files, so that no process waits on a full pipe; all are killed if any outlives `timeout`.
    """
    logs = [log_dir / f"process_{index}.log" for index in range(len(commands))]
    with contextlib.ExitStack() as files:
        processes = [
            subprocess.Popen([sys.executable, *args], env=dict(os.environ, JAX_PLATFORMS="cpu", **env),
                             stdout=files.enter_context(log.open("w")), stderr=subprocess.STDOUT)
            for (args, env), log in zip(commands, logs)
        ]
        deadline = time.monotonic() + timeout
        try:
            codes = [process.wait(timeout=max(deadline - time.monotonic(), 1)) for process in processes]
        finally:
            for process in processes:
                process.kill()
    return [(code, log.read_text()) for code, log in zip(codes, logs)]


def train_two_processes(log_dir: Path, *per_process_args: list[str], program: tuple[str, ...] = TRAIN) -> list[tuple[int, str]]:
    """Processes 0 and 1 of one distributed run of `program`, each with its arguments: their exit codes and outputs."""
    address = f"localhost:{free_port()}"
    return run_commands([
        ([*program, *args], dict(JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(index)))
        for index, args in enumerate(per_process_args)
    ], log_dir)


def train_one_process_two_devices(log_dir: Path, *args: str) -> tuple[int, str]:
    """The same command in one process that has two virtual CPU devices."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    return run_commands([([*TRAIN, *args], dict(XLA_FLAGS=flags))], log_dir)[0]


def assert_same_run(run_dir, reference_dir):
    assert (run_dir / "metrics.csv").read_bytes() == (reference_dir / "metrics.csv").read_bytes()
    evaluation, reference = (json.loads((folder / "eval.json").read_text()) for folder in (run_dir, reference_dir))
    assert (evaluation["greedy"], evaluation["sampled"]) == (reference["greedy"], reference["sampled"])


@pytest.mark.slow  # Two training commands each, one of them in two processes at once.
@pytest.mark.parametrize("agent, parallel", [("cnap", "data"), ("ppo", "seeds")])
def test_two_processes_train_what_one_process_on_two_devices_trains(tmp_path, agent, parallel):
    run = [*ARGS, "--agent", agent, "--parallel", parallel, "--out", str(tmp_path)]
    results = train_two_processes(tmp_path, [*run, "--name", "two"], [*run, "--name", "two"])
    assert [code for code, _ in results] == [0, 0], results
    assert train_one_process_two_devices(tmp_path, *run, "--name", "one")[0] == 0
    assert_same_run(tmp_path / "two", tmp_path / "one")
    processes = (tmp_path / "two" / "processes.jsonl").read_text().splitlines()
    assert len(processes) == 1  # Written by process 0 alone.
    assert (tmp_path / "two" / "params").is_dir()


@pytest.mark.slow  # Three training commands, two of them in two processes at once.
def test_a_stop_asked_by_one_process_stops_both_and_both_resume(tmp_path):
    run = [*ARGS, "--out", str(tmp_path), "--name", "two"]
    results = train_two_processes(tmp_path, run, [*run, "--time-limit", "0.001"])
    assert [code for code, _ in results] == [124, 124], results
    assert all("stopped by the time limit after update 0" in output for _, output in results)
    assert saved_steps(tmp_path / "two") == [0]
    resume = ["--resume", str(tmp_path / "two"), "--devices", "0"]
    assert [code for code, _ in train_two_processes(tmp_path, resume, resume)] == [0, 0]
    assert train_one_process_two_devices(tmp_path, *ARGS, "--out", str(tmp_path), "--name", "one")[0] == 0
    assert_same_run(tmp_path / "two", tmp_path / "one")


def test_a_multihost_run_on_some_devices_only_is_refused(tmp_path):
    run = [*ARGS[:-2], "--devices", "1", "--out", str(tmp_path), "--name", "two"]
    results = train_two_processes(tmp_path, run, run)
    assert [code for code, _ in results] == [2, 2]
    assert all("error: a run of 2 processes trains on the devices of all of them: pass --devices 0." in output for _, output in results)
    assert not (tmp_path / "two").exists()


def test_processes_naming_different_run_folders_are_refused(tmp_path):
    run = [*ARGS, "--out", str(tmp_path / "runs")]
    results = train_two_processes(tmp_path, [*run, "--name", "a"], [*run, "--name", "b"])
    assert [code for code, _ in results] == [2, 2]
    assert all("error: the processes of this run name different run folders" in output for _, output in results)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_processes_resuming_different_run_folders_are_refused(tmp_path):
    folders = [tmp_path / "a", tmp_path / "b"]
    for folder in folders:
        (folder / "checkpoints").mkdir(parents=True)
    results = train_two_processes(tmp_path, *[["--resume", str(folder), "--devices", "0"] for folder in folders])
    assert [code for code, _ in results] == [2, 2], results
    assert all(f"error: the processes of this run name different run folders ({folders[0]}, {folders[1]}); give every "
               "process the same --resume." in output for _, output in results)


def test_a_run_folder_in_use_stops_every_process_in_one_sentence(tmp_path):
    run_dir = tmp_path / "runs" / "two"
    holder = subprocess.Popen([sys.executable, str(HOLD_RUN_FOLDER), str(run_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        results = train_two_processes(tmp_path, *[[*ARGS, "--out", str(tmp_path / "runs"), "--name", "two"]] * 2)
    finally:
        holder.kill()
    assert [code for code, _ in results] == [2, 2], results
    assert f"error: {run_dir} is in use" in results[0][1]
    assert "error: process 0 of this run failed to lock the run folder; its output says why." in results[1][1]


def test_a_check_failing_on_one_process_stops_both_in_one_sentence(tmp_path):
    run = [*ARGS, "--out", str(tmp_path / "runs"), "--name", "two"]
    results = train_two_processes(tmp_path, run, run, program=(FAIL_ON_ONE_PROCESS, "check_fits", "1"))
    assert [code for code, _ in results] == [2, 2], results
    assert "error: process 1 of this run failed to check the devices; its output says why." in results[0][1]
    assert "error: the devices are too small (injected)." in results[1][1]


@pytest.mark.slow  # Compiles the training program in two processes.
def test_a_write_failing_on_process_0_during_training_stops_both(tmp_path):
    run = [*ARGS, "--out", str(tmp_path / "runs"), "--name", "two"]
    results = train_two_processes(tmp_path, run, run, program=(FAIL_ON_ONE_PROCESS, "log_updates", "0"))
    assert results[0][0] != 0 and "error: the disk is full" in results[0][1], results[0]
    assert results[1][0] == 2 and "error: process 0 of this run failed to log the metrics; its output says why." in results[1][1]
    assert saved_steps(tmp_path / "runs" / "two") == [0, 2]  # Chunks of one update: the third failed; kept for --resume.
