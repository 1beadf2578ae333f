"""What a long command is doing: a phase with its elapsed seconds, and durations a user can plan with.

XLA compiles a training or evaluation program for tens of seconds to minutes before the first
step runs, and a progress bar started before that shows 0% and a meaningless rate. `phase`
names such a wait and counts its seconds (once a second on a terminal, once at the end in a
log file); the progress bars start after it, so their rates and ETAs leave compilation out.
`compile_time` measures how much of a block went to making its programs, `PhaseSeconds` splits a
command's seconds into its phases and that making, and `use_compilation_cache` keeps the programs
on disk, so that a resumed or repeated run reads them back.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax

TICK_SECONDS = 1.0
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
"""JAX's monitoring events of making a program: tracing, lowering, and compiling it or reading it from the persistent cache."""
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
COMPILATION_CACHE_FOLDER = "jax_cache"
"""The folder of compiled programs that the commands keep beside their run folders."""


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


@dataclasses.dataclass
class CompileTime:
    """What a block spent making XLA programs (see `compile_time`)."""

    spans: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    """(start, end) wall times of each tracing, lowering or compilation; nested ones overlap."""
    cache_hits: int = 0
    """Programs read from JAX's persistent compilation cache instead of compiled."""

    @property
    def seconds(self) -> float:
        """The wall seconds covered by at least one span: a jit traced inside another's tracing counts once."""
        total, covered_until = 0.0, -float("inf")
        for start, end in sorted(self.spans):
            total += max(0.0, end - max(start, covered_until))
            covered_until = max(covered_until, end)
        return total


@contextlib.contextmanager
def compile_time() -> Iterator[CompileTime]:
    """Collects, from JAX's monitoring events, the programs the block traces, lowers and compiles (or reads back)."""
    clock = CompileTime()

    def on_span(event: str, start: float, end: float, **_) -> None:
        if event in COMPILE_EVENTS:
            clock.spans.append((start, end))

    def on_event(event: str, **_) -> None:
        if event == CACHE_HIT_EVENT:
            clock.cache_hits += 1

    jax.monitoring.register_event_time_span_listener(on_span)
    jax.monitoring.register_event_listener(on_event)
    try:
        yield clock
    finally:
        jax.monitoring.unregister_event_time_span_listener(on_span)
        jax.monitoring.unregister_event_listener(on_event)


def compile_ahead(program: Any, args: tuple, label: str, name: str) -> Any:
    """`program.lower(*args).compile()` (a jitted function's executable) as phase `label`, saying when the `name` program came from the persistent cache."""
    with compile_time() as clock, phase(label):
        compiled = program.lower(*args).compile()
    if clock.cache_hits:
        print(f"(the {name} program came from the persistent compilation cache)", file=sys.stderr)
    return compiled


@dataclasses.dataclass
class PhaseSeconds:
    """A command's seconds by phase, each less what it spent making programs, which is counted apart (see `timed`)."""

    running: dict[str, float] = dataclasses.field(default_factory=dict)
    """phase -> the wall seconds of its blocks, less their tracing, lowering and compiling."""
    compile_seconds: float = 0.0
    """The tracing, lowering and compiling (or reading back) of every program the timed blocks made."""
    cache_hits: int = 0
    """Programs the timed blocks read from the persistent compilation cache."""

    @contextlib.contextmanager
    def timed(self, phase_name: str) -> Iterator[None]:
        """Adds the block's seconds to phase `phase_name`, and the programs it made to `compile_seconds`, also when it raises.

        The block should wait for its results (`jax.block_until_ready`, `jax.device_get`):
        JAX dispatches asynchronously, and work still running at its end counts to the next.
        """
        start = time.perf_counter()
        with compile_time() as clock:
            try:
                yield
            finally:
                making = clock.seconds
                self.running[phase_name] = self.running.get(phase_name, 0.0) + time.perf_counter() - start - making
                self.compile_seconds += making
                self.cache_hits += clock.cache_hits


def use_compilation_cache(folder: Path) -> str:
    """Keeps the programs XLA compiles from now on in `folder` (JAX's persistent compilation cache) and returns the folder in use.

    A cache already set (`JAX_COMPILATION_CACHE_DIR`, or `jax.config`) is left as it is. A
    program read back is the executable XLA would compile again, so results do not change.
    """
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    jax.config.update("jax_compilation_cache_dir", str(folder))
    return str(folder)
