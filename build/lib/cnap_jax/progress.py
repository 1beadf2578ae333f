"""What a long command is doing: a phase with its elapsed seconds, and durations a user can plan with.

XLA compiles a training or evaluation program for tens of seconds to minutes before the first
step runs, and a progress bar started before that shows 0% and a meaningless rate. `phase`
names such a wait and counts its seconds (once a second on a terminal, once at the end in a
log file); the progress bars start after it, so their rates and ETAs leave compilation out.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Iterator

TICK_SECONDS = 1.0


def format_duration(seconds: float) -> str:
    """`seconds` as `42 s`, `12 min 5 s` or `3 h 20 min`."""
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60} min"


@contextlib.contextmanager
def phase(label: str) -> Iterator[None]:
    """Shows `label` and the seconds it has taken on stderr while the block runs, then its duration."""
    start = time.perf_counter()
    done = threading.Event()
    live = sys.stderr.isatty()

    def tick() -> None:
        while not done.wait(TICK_SECONDS):
            print(f"\r{label}... {format_duration(time.perf_counter() - start)}", end="", file=sys.stderr, flush=True)

    if live:
        ticker = threading.Thread(target=tick, daemon=True)
        ticker.start()
    else:
        print(f"{label}...", file=sys.stderr, flush=True)
    try:
        yield
    finally:
        done.set()
        if live:
            ticker.join()
        ending = "\r" if live else ""
        print(f"{ending}{label}: {format_duration(time.perf_counter() - start)}", file=sys.stderr, flush=True)
