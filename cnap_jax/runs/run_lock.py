"""An exclusive lock on a run folder while a process trains or resumes into it.

The lock is an `fcntl.flock` on `RUN_DIR/train.lock`. The operating system releases it when
the process that holds it ends, however it ends, so a lock can never outlive its holder. The
file also records the holder's pid and host, for the message a second process prints; it is
emptied, never deleted, when the holder finishes, since a process that opened the file just
before its deletion would lock a file nobody else sees. A file that still names a holder when
its lock is free was left by a process that was killed: that lock is taken over with a warning.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

LOCK_FILE = "train.lock"


class RunLocked(RuntimeError):
    """Another process holds the run folder's lock; the message names its pid and host."""


def _holder(lock_file) -> dict | None:
    lock_file.seek(0)
    text = lock_file.read()
    try:
        return json.loads(text) if text else None
    except json.JSONDecodeError:
        return None


def _describe(holder: dict | None) -> str:
    return f"process {holder['pid']} on {holder['host']}" if holder else "another process"


@contextlib.contextmanager
def hold_run_folder(run_dir: Path) -> Iterator[None]:
    """Holds the exclusive lock of `run_dir` (created if missing) for the duration of the block.

    A folder created here that holds nothing but the lock file at the end is removed, with the
    folders above it created here that are then empty, so that a command refused before it
    wrote anything leaves no folder behind.

    Raises:
      RunLocked: another live process holds it.
    """
    run_dir = Path(os.path.abspath(run_dir))  # Without `..`: mkdir would make the folder before it, and none would remove it.
    created = [folder for folder in (run_dir, *run_dir.parents) if not folder.exists()]  # The run folder first.
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / LOCK_FILE, "a+") as lock_file:
        try:
            fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunLocked(
                f"{run_dir} is in use by {_describe(_holder(lock_file))}, which is training into it; "
                "wait for it to finish or stop it first."
            ) from None
        stale = _holder(lock_file)
        if stale is not None:
            print(f"warning: taking over the lock of {run_dir} left by {_describe(stale)}, which has ended.", file=sys.stderr)
        lock_file.truncate(0)
        lock_file.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname()}))
        lock_file.flush()
        try:
            yield
        finally:
            lock_file.truncate(0)
            # The run folder may be gone already: a new run that fails before its first checkpoint removes it.
            if created and (not run_dir.is_dir() or os.listdir(run_dir) == [LOCK_FILE]):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(run_dir / LOCK_FILE)
                _remove_empty_folders(created)


def _remove_empty_folders(folders: list[Path]) -> None:
    """Removes `folders` in their order, each one if it is empty (or passed over if gone), stopping at the first that is not."""
    for folder in folders:
        try:
            os.rmdir(folder)
        except FileNotFoundError:
            continue
        except OSError:  # Not empty: another process's run, or this one's compilation cache.
            return
