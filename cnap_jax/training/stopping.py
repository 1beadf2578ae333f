"""Graceful stops: SIGTERM, SIGINT and a time limit end training at the next chunk boundary.

Schedulers send SIGTERM some time before they kill a job, and Ctrl-C sends SIGINT. Either
one, or a time limit about to run out, asks training to stop; the training loop checks
between jitted chunks, saves a checkpoint and raises `TrainingStopped`, whose message names
the checkpoint and the command that continues the run. A second SIGINT interrupts without
saving (`KeyboardInterrupt`): at once during a compilation, whose wait takes signals, but
during training only once the chunk in flight returns, since Python runs its signal handlers
between XLA's calls and a chunk is one (the command then ends through
`cnap_jax.failures.exit_process`, as the compilation may still run). A multi-host run
stops where any of its processes asks (`agreed_reason`); a second SIGINT there interrupts only
the process that receives it, and every process then waits until jax's coordination service
times out.

Exit codes follow the shell's 128 + signal convention (143 for SIGTERM, 130 for SIGINT); a
time limit exits with 124, as `timeout(1)` does, so that a job script can tell "continue me"
from a failure.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from cnap_jax.training.checkpoints import RunCheckpointer
from cnap_jax.training.parallel import gather_from_processes, to_host

TIME_LIMIT_EXIT_CODE = 124


class TrainingStopped(Exception):
    """Training stopped on request after saving a checkpoint of `update`; the message says where and how to continue."""

    def __init__(self, message: str, exit_code: int, update: int):
        super().__init__(message)
        self.exit_code = exit_code
        self.update = update


class StopRequests:
    """What asks a training loop to stop: a signal received, or a time limit that the next chunk would pass.

    Args:
      time_limit: seconds this process may train for, counted from the object's creation;
        None: no limit.
    """

    def __init__(self, time_limit: float | None = None):
        self._deadline = None if time_limit is None else time.monotonic() + time_limit
        self.signal_number: int | None = None

    def receive(self, signal_number: int, frame: object) -> None:
        """The signal handler: the first SIGTERM or SIGINT asks for a stop, a second SIGINT interrupts."""
        if self.signal_number == signal.SIGINT and signal_number == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal_number = signal_number
        print(
            f"{signal.Signals(signal_number).name} received: stopping after the chunk or compilation in flight "
            "(Ctrl-C again stops as soon as the computation in flight returns, without saving it).", file=sys.stderr,
        )

    def reason(self, next_chunk_seconds: float = 0.0) -> tuple[str, int] | None:
        """Why to stop before a chunk expected to take `next_chunk_seconds`, and the exit code; None: go on."""
        if self.signal_number is not None:
            return _stop_reason(128 + self.signal_number)
        if self._deadline is not None and time.monotonic() + next_chunk_seconds > self._deadline:
            return _stop_reason(TIME_LIMIT_EXIT_CODE)
        return None


def _stop_reason(exit_code: int) -> tuple[str, int]:
    """What stopped training, in words, with its exit code."""
    return ("the time limit" if exit_code == TIME_LIMIT_EXIT_CODE else signal.Signals(exit_code - 128).name), exit_code


def agreed_reason(requested: tuple[str, int] | None) -> tuple[str, int] | None:
    """The stop that the lowest-indexed process asking for one asks for, the same on every process of a multi-host run.

    The processes of a run compute together, so they stop together: one that stopped alone
    would leave the others waiting for it.
    """
    exit_codes = gather_from_processes(np.array(0 if requested is None else requested[1], np.int32))
    return next((_stop_reason(int(code)) for code in exit_codes if code), None)


@contextlib.contextmanager
def stop_requests(time_limit: float | None = None) -> Iterator[StopRequests]:
    """Catches SIGTERM and SIGINT for the duration of the block, restoring the previous handlers after it.

    Only the main thread can install signal handlers; elsewhere only the time limit applies.
    """
    requests = StopRequests(time_limit)
    if threading.current_thread() is not threading.main_thread():
        yield requests
        return
    caught = (signal.SIGTERM, signal.SIGINT)
    previous = {number: signal.signal(number, requests.receive) for number in caught}
    try:
        yield requests
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


RESUME_COMMAND = "python -m cnap_jax.train --resume"
"""The command that continues a run, followed by its folder."""


def stop_if_requested(stop: StopRequests, next_chunk_seconds: float, states: Any, checkpointer: RunCheckpointer) -> None:
    """Saves the train states of all seeds `[S, ...]` and raises `TrainingStopped` if `stop` asks for it.

    Args:
      stop: what may ask training to stop.
      next_chunk_seconds: how long the next chunk is expected to take (for the time limit).
      states: the train states after the last chunk.
      checkpointer: the run's; the states are saved unless they already are.
    """
    requested = agreed_reason(stop.reason(next_chunk_seconds))
    if requested is None:
        return
    reason, exit_code = requested
    step = int(to_host(states.update).flat[0])
    if checkpointer.latest_step() != step:
        checkpointer.save(states)
    raise TrainingStopped(
        f"stopped by {reason} after update {step} of {checkpointer.config.ppo.num_updates}; checkpoint "
        f"{checkpointer.step_path(step)} saved. Continue with: {RESUME_COMMAND} {checkpointer.directory.parent}",
        exit_code,
        step,
    )
