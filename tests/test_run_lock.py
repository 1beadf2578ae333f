"""The run folder's lock: a second process stops at once, naming the holder; a dead holder's lock is taken over."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cnap_jax.cli import main
from cnap_jax.runs.run_lock import LOCK_FILE, RunLocked, hold_run_folder
from tiny_runs import TINY_ARGS

HOLDER = Path(__file__).parent / "scripts" / "hold_run_folder.py"


@pytest.fixture
def held_folder(tmp_path):
    """A run folder whose lock another process holds; yields (folder, that process)."""
    run_dir = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, str(HOLDER), str(run_dir)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline() == "held\n"
    yield run_dir, holder
    holder.kill()
    holder.wait()


def test_a_second_process_stops_at_once_naming_the_holder(held_folder, capsys):
    run_dir, holder = held_folder
    with pytest.raises(RunLocked, match=f"in use by process {holder.pid} on {socket.gethostname()}"):
        with hold_run_folder(run_dir):
            pass
    assert main([*TINY_ARGS, "--out", str(run_dir.parent), "--name", run_dir.name]) == 2
    assert capsys.readouterr().err.startswith(f"error: {run_dir} is in use by process {holder.pid}")
    assert main(["--resume", str(run_dir)]) == 2
    assert f"is in use by process {holder.pid}" in capsys.readouterr().err
    assert os.listdir(run_dir) == [LOCK_FILE], "the refused processes wrote nothing"


def test_the_lock_of_a_killed_process_is_taken_over_with_a_warning(held_folder, capsys):
    run_dir, holder = held_folder
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with hold_run_folder(run_dir):
        assert json.loads((run_dir / LOCK_FILE).read_text()) == {"pid": os.getpid(), "host": socket.gethostname()}
    warning = capsys.readouterr().err
    assert warning == f"warning: taking over the lock of {run_dir} left by process {holder.pid} on {socket.gethostname()}, which has ended.\n"
    with hold_run_folder(run_dir):  # Released cleanly: no warning this time.
        pass
    assert capsys.readouterr().err == ""


@pytest.mark.slow  # Two training processes starting up: about 30 s on the 2-core CPU.
def test_two_training_commands_on_one_folder_the_second_stops_at_once(tmp_path):
    command = [sys.executable, "-m", "cnap_jax.train", *TINY_ARGS, "--out", str(tmp_path), "--name", "twin"]
    first = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lock = tmp_path / "twin" / LOCK_FILE
    while not (lock.exists() and lock.read_text()):
        assert first.poll() is None, "the first process ended before it locked its folder"
        time.sleep(0.05)
    second = subprocess.run(command, capture_output=True, text=True, timeout=300)
    first.send_signal(signal.SIGTERM)
    first.wait()
    assert second.returncode == 2
    assert second.stderr.splitlines()[-1].startswith(f"error: {tmp_path / 'twin'} is in use by process {first.pid} on ")
