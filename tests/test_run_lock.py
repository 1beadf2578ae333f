"""The run folder's lock: a second process stops at once, naming the holder; a dead holder's lock is taken over."""

import json
import os
import signal
import socket
import subprocess
import sys

import pytest

from cnap_jax.cli import main
from cnap_jax.run_lock import LOCK_FILE, RunLocked, hold_run_folder
from tiny_runs import TINY_ARGS

HOLDER = """
import sys, time
from cnap_jax.run_lock import hold_run_folder
with hold_run_folder(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
"""


@pytest.fixture
def held_folder(tmp_path):
    """A run folder whose lock another process holds; yields (folder, that process)."""
    run_dir = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(run_dir)], stdout=subprocess.PIPE, text=True)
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
