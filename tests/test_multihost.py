"""A run of two processes (jax.distributed on this CPU, one device each) equals one process on two devices.

Every process computes, process 0 alone writes the run folder, and a stop asked for by one
process stops both at the same checkpoint, from which both resume.
"""

import json
import os
import socket
import subprocess
import sys

import pytest

from tiny_runs import saved_steps

pytestmark = pytest.mark.slow  # Five training commands, two of them in two processes at once.

ARGS = [
    "--env", "mountaincar", "--seeds", "2", "--total-steps", "128", "--num-envs", "2", "--unroll-length", "16",
    "--minibatches", "2", "--epochs", "1", "--episode-length", "10", "--eval-episodes", "5", "--checkpoint-every", "2",
    "--devices", "0",
]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return probe.getsockname()[1]


def train(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cnap_jax.train", *args], env=dict(os.environ, JAX_PLATFORMS="cpu", **(env or {})),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def finish(process: subprocess.Popen) -> tuple[int, str]:
    output, _ = process.communicate(timeout=600)
    return process.returncode, output


def train_two_processes(*per_process_args: list[str]) -> list[tuple[int, str]]:
    """Runs `python -m cnap_jax.train` as processes 0 and 1 of one distributed run; their exit codes and outputs."""
    address = f"localhost:{free_port()}"
    processes = [
        train(*args, env=dict(JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(index)))
        for index, args in enumerate(per_process_args)
    ]
    return [finish(process) for process in processes]


def train_one_process_two_devices(*args: str) -> tuple[int, str]:
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2"
    return finish(train(*args, env=dict(XLA_FLAGS=flags)))


def assert_same_run(run_dir, reference_dir):
    assert (run_dir / "metrics.csv").read_bytes() == (reference_dir / "metrics.csv").read_bytes()
    evaluation, reference = (json.loads((folder / "eval.json").read_text()) for folder in (run_dir, reference_dir))
    assert (evaluation["greedy"], evaluation["sampled"]) == (reference["greedy"], reference["sampled"])


@pytest.mark.parametrize("agent, parallel", [("cnap", "data"), ("ppo", "seeds")])
def test_two_processes_train_what_one_process_on_two_devices_trains(tmp_path, agent, parallel):
    run = [*ARGS, "--agent", agent, "--parallel", parallel, "--out", str(tmp_path)]
    results = train_two_processes([*run, "--name", "two"], [*run, "--name", "two"])
    assert [code for code, _ in results] == [0, 0], results
    assert train_one_process_two_devices(*run, "--name", "one")[0] == 0
    assert_same_run(tmp_path / "two", tmp_path / "one")
    processes = (tmp_path / "two" / "processes.jsonl").read_text().splitlines()
    assert len(processes) == 1  # Written by process 0 alone.
    assert (tmp_path / "two" / "params").is_dir()


def test_a_stop_asked_by_one_process_stops_both_and_both_resume(tmp_path):
    run = [*ARGS, "--out", str(tmp_path), "--name", "two"]
    results = train_two_processes(run, [*run, "--time-limit", "0.001"])
    assert [code for code, _ in results] == [124, 124], results
    assert all("stopped by the time limit after update 0" in output for _, output in results)
    assert saved_steps(tmp_path / "two") == [0]
    resume = ["--resume", str(tmp_path / "two"), "--devices", "0"]
    assert [code for code, _ in train_two_processes(resume, resume)] == [0, 0]
    assert train_one_process_two_devices(*ARGS, "--out", str(tmp_path), "--name", "one")[0] == 0
    assert_same_run(tmp_path / "two", tmp_path / "one")


def test_a_multihost_run_on_some_devices_only_is_refused(tmp_path):
    run = [*ARGS[:-2], "--devices", "1", "--out", str(tmp_path), "--name", "two"]
    results = train_two_processes(run, run)
    assert [code for code, _ in results] == [2, 2]
    assert all("error: a run of 2 processes trains on the devices of all of them: pass --devices 0." in output for _, output in results)
    assert not (tmp_path / "two").exists()
