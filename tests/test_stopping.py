"""Signals and time limits: the run stops with a checkpoint, and the resumed run equals an uninterrupted one bit for bit."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cnap_jax.cli import main
from cnap_jax.runs import training_run
from cnap_jax.runs.folder import RunFolder
from cnap_jax.training import chunked
from cnap_jax.training.stopping import TIME_LIMIT_EXIT_CODE
from tiny_runs import NUM_UPDATES, TINY_ARGS, assert_trees_equal, final_state, saved_steps


@pytest.mark.parametrize(
    "signal_number, exit_code",
    [
        (signal.SIGKILL, -signal.SIGKILL),
        (signal.SIGTERM, 128 + signal.SIGTERM),
        pytest.param(signal.SIGINT, 128 + signal.SIGINT, marks=pytest.mark.slow),  # SIGTERM's path, another exit code.
    ],
    ids=["SIGKILL", "SIGTERM", "SIGINT"],
)
def test_a_signal_then_resume_equals_uninterrupted_run(tmp_path, reference_run, capsys, signal_number, exit_code):
    reference = reference_run.run_dir
    run_dir = tmp_path / "run"
    log = (tmp_path / "killed.log").open("w")
    process = subprocess.Popen(
        [sys.executable, "-m", "cnap_jax.train", *TINY_ARGS, "--out", str(tmp_path), "--name", "run"],
        stdout=log, stderr=subprocess.STDOUT,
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

    # Resumed in this process: a new process is what the signal tested, and this one has jax loaded.
    capsys.readouterr()
    assert main(["--resume", str(run_dir)]) == 0
    assert f"resuming {run_dir} from checkpoint {stopped_at} " in capsys.readouterr().out

    assert_trees_equal(final_state(reference), final_state(run_dir))
    assert (run_dir / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()
    evaluation = lambda folder: {mode: json.loads((folder / "eval.json").read_text())[mode] for mode in ("greedy", "sampled")}  # noqa: E731
    assert evaluation(run_dir) == evaluation(reference)


def test_a_time_limit_stops_with_a_checkpoint_and_the_resumed_run_equals_an_uninterrupted_one(tmp_path, reference_run, capsys):
    reference = reference_run.run_dir
    run_dir = tmp_path / "run"
    capsys.readouterr()
    assert main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run", "--time-limit", "0"]) == 2
    assert capsys.readouterr().err == "error: time_limit must be a positive number of seconds; got 0.0.\n"
    assert main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run", "--time-limit", "0.001"]) == TIME_LIMIT_EXIT_CODE
    assert capsys.readouterr().err.splitlines()[-1].startswith(f"stopped by the time limit after update 0 of {NUM_UPDATES}; ")
    assert saved_steps(run_dir) == [0]
    stopped = RunFolder(run_dir).read_processes()[0]["seconds"]
    assert "evaluate" not in stopped and stopped["compile"] > 0, "the stopped process recorded its seconds up to the stop"
    # A resumed process that trains no update is not to be resubmitted: exit 2, not 124.
    assert main(["--resume", str(run_dir), "--time-limit", "0.001"]) == 2
    assert capsys.readouterr().err.splitlines()[-1] == (
        "error: the time limit of 0.001 s ran out before this process trained an update (compiling takes part of it); "
        "give a longer --time-limit.")
    assert saved_steps(run_dir) == [0]
    assert main(["--resume", str(run_dir)]) == 0
    assert_trees_equal(final_state(reference), final_state(run_dir))
    assert (run_dir / "metrics.csv").read_bytes() == (reference / "metrics.csv").read_bytes()


@pytest.mark.parametrize("interrupted", ["make_layout", "compile_chunk"], ids=["before-update-0", "after-update-0"])
def test_a_second_ctrl_c_keeps_the_checkpoint_of_update_0_and_nothing_before_it(tmp_path, reference_run, capsys, monkeypatch, interrupted):
    # What a second SIGINT raises once the call in flight returns: here, before the initialization or
    # when the training program's compilation ends, after CNAP's pre-training would have been saved as update 0.
    def second_ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(training_run if interrupted == "make_layout" else chunked, interrupted, second_ctrl_c)
    run_dir = tmp_path / "run"
    capsys.readouterr()
    assert main([*TINY_ARGS, "--out", str(tmp_path), "--name", "run"]) == 128 + signal.SIGINT
    last_line = capsys.readouterr().err.splitlines()[-1]
    if interrupted == "make_layout":
        assert last_line == "interrupted; nothing was kept."
        assert not run_dir.exists(), "a run that saved nothing should not block its name"
        return
    assert last_line == f"interrupted; continue from the newest checkpoint with: python -m cnap_jax.train --resume {run_dir}"
    assert saved_steps(run_dir) == [0]
    monkeypatch.undo()
    assert main(["--resume", str(run_dir)]) == 0
    assert_trees_equal(final_state(reference_run.run_dir), final_state(run_dir))
    assert (run_dir / "metrics.csv").read_bytes() == (reference_run.run_dir / "metrics.csv").read_bytes()


def test_a_signal_during_a_compilation_ends_the_process_with_its_exit_code_not_a_crash():
    # The main thread's wait for XLA's compiling thread takes signals; finalizing the interpreter
    # under that thread crashed with SIGSEGV (exit 139) before `exit_process`.
    script = Path(__file__).parent / "scripts" / "interrupted_compilation.py"
    completed = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert completed.returncode == 128 + signal.SIGINT, completed.stdout + completed.stderr[-2000:]
    assert completed.stdout.startswith("interrupted ")
