"""One sentence per expected failure, instead of a traceback; `--debug` shows the traceback.

`describe(error)` turns the failures a user can meet and fix (a full disk, a path that
cannot be written, the device's memory, a run folder in use) into one sentence that says
what happened, where, and what to do. `exit_process(code)` ends a command stopped by a
signal without the interpreter's finalization, which crashes while jax still compiles.
`quiet_library_noise()` silences what orbax, tensorstore and asyncio print around such a
failure: the tracebacks of their background threads and of the event loops they close, which
bury the one useful line. It also puts JAX's warning about a compilation-cache entry it cannot
read on one line.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import signal
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import NoReturn

import jax

from cnap_jax.config import ConfigError, ScriptRefusal

OUT_OF_MEMORY_ADVICE = "lower --num-envs, --unroll-length or --seeds (or --minibatches' minibatch size by raising --minibatches)"


class WriteFailed(RuntimeError):
    """Writing a file of the run folder failed; the message names the path, the size and the cause.

    Args:
      path: the file or folder being written.
      size: bytes being written.
      cause: the error that stopped it.
    """

    def __init__(self, path: Path, size: int, cause: BaseException):
        self.path, self.size, self.cause = Path(path), size, cause
        self.disk_full = _is_disk_full(cause)
        what = "the disk is full" if self.disk_full else f"a write failed ({first_line(cause)})"
        super().__init__(f"{what}: writing {format_bytes(size)} to {self.path} did not complete.")


def format_bytes(size: float) -> str:
    """`size` bytes in the largest unit that keeps it at least 1: 512 B, 7.4 kB, 58.3 GB."""
    for unit in ("B", "kB", "MB", "GB"):
        if size < 1000:
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1000
    return f"{size:.1f} TB"


def first_line(error: BaseException, limit: int = 200) -> str:
    """The first line of `error`'s message, cut to `limit` characters (tensorstore's run to pages of JSON)."""
    text = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_disk_full(error: BaseException) -> bool:
    # tensorstore reports ENOSPC as a ValueError naming the OS error code.
    return getattr(error, "errno", None) == errno.ENOSPC or "No space left on device" in str(error)


def _os_error_sentence(error: OSError) -> str:
    path = error.filename or "a file"
    sentences = {
        errno.ENOSPC: f"the disk is full: writing {path} failed; free some space and run the command again.",
        errno.EROFS: f"{path} is on a read-only file system; choose a writable place for it.",
        errno.EACCES: f"no permission to write {path}; choose a writable place for it.",
        errno.EPERM: f"no permission to write {path}; choose a writable place for it.",
        errno.ENOTDIR: f"{path}: a part of this path is a file, not a folder.",
        errno.ENOENT: f"{path} does not exist.",
        errno.EISDIR: f"{path} is a folder, not a file.",
    }
    if error.errno in sentences:
        return sentences[error.errno]
    detail = (error.strerror or first_line(error)).rstrip(".")
    return f"{error.filename}: {detail}." if error.filename else f"{detail}."


def check_script_arguments(positive: dict[str, float | None], folders: dict[str, Path]) -> None:
    """Ends a script of `experiments/` in one sentence, before any work, on a bad size or folder.

    Args:
      positive: flag -> a value that must be at least 1 (None: not given).
      folders: flag -> a folder that must be writable, or creatable (`check_writable_folder`).
    """
    for flag, value in positive.items():
        if value is not None and value < 1:
            raise ScriptRefusal(f"{flag} must be positive; got {value}.")
    for flag, folder in folders.items():
        try:
            check_writable_folder(folder, flag)
        except ConfigError as error:
            raise ScriptRefusal(str(error)) from None


def check_writable_folder(out: Path, flag: str = "--out", given: Path | None = None) -> None:
    """Raises ConfigError unless `out`, or the nearest folder above it that exists, is a writable folder.

    The message names `given` (default: `out`) as the value of `flag`.
    """
    given = out if given is None else given
    existing = out.absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{flag} {given}: {existing} is a file, not a folder; choose another {flag}.")
    # A folder made and removed there: os.access says yes to root where a virtual file system (/proc) refuses new files.
    try:
        tempfile.TemporaryDirectory(dir=existing, prefix=".write-check-").cleanup()
    except OSError as error:
        raise ConfigError(f"{flag} {given}: {existing} cannot be written ({error.strerror or first_line(error)}); choose another {flag}.") from None


def check_writable_file(path: Path, flag: str, example: str, formats: Iterable[str]) -> None:
    """Raises ConfigError unless `path` names a file (not a folder) of one of `formats`, in a folder that exists or can be made and written.

    Args:
      path: the file a command will write.
      flag: its command-line flag, for the message.
      example: a file name to suggest when `path` is a folder or of another format.
      formats: the extensions its writer knows, without the dot.
    """
    if path.is_dir():
        raise ConfigError(f"{flag} {path} is a folder; name the file to write, e.g. {flag} {path / example}.")
    formats = sorted(formats)
    if path.suffix[1:].lower() not in formats:
        given = f"the extension {path.suffix}" if path.suffix else "no extension"
        raise ConfigError(f"{flag} {path} has {given}, which names no format it writes ({', '.join(formats)}); "
                          f"e.g. {flag} {path.with_name(path.stem + Path(example).suffix)}.")
    check_writable_folder(path.parent, flag, given=path)


def write_atomically(path: Path, text: str) -> None:
    """Replaces the file `path` by `text` at once: a process killed meanwhile leaves the old file or the new, never part of one."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(text)
    os.replace(temporary, path)


class Terminated(BaseException):
    """SIGTERM arrived (`sigterm_raises`): the command ends as Ctrl-C ends it, with its sentence.

    A BaseException, as KeyboardInterrupt is, so that no `except Exception` on the way turns it into another failure.
    """


def _raise_terminated(signal_number: int, frame: object) -> None:
    raise Terminated


def stopped_by(stop: KeyboardInterrupt | Terminated) -> tuple[str, int]:
    """How a command's last line names its stop, and its exit code: ("interrupted", 130) for Ctrl-C, ("stopped by SIGTERM", 143)."""
    if isinstance(stop, KeyboardInterrupt):
        return "interrupted", 128 + signal.SIGINT
    return "stopped by SIGTERM", 128 + signal.SIGTERM


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """SIGTERM raises `Terminated` in the main thread during the block, as Ctrl-C raises KeyboardInterrupt.

    A job scheduler stops a command with SIGTERM: the command then ends in its one sentence (and
    exit code 143) instead of dying without a word. Training's own handler (`stop_requests`)
    takes SIGTERM over while it trains. Off the main thread the block runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def signals_held_back() -> Iterator[None]:
    """Holds back Ctrl-C and SIGTERM during the block, then delivers the first that came, so that the block is never cut short.

    Python handlers, not a signal mask: another thread (JAX's, orbax's) would take a signal that
    the main thread masked, and Python would run its handler in the main thread all the same.
    Only the main thread can set handlers; elsewhere the block runs as it is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []
    # SIGINT last: once its own handler is back, a Ctrl-C raises at once, and nothing is left to put back. None: set outside Python.
    numbers = [number for number in (signal.SIGTERM, signal.SIGINT) if signal.getsignal(number) is not None]
    previous = {number: signal.signal(number, lambda number, frame: received.append(number)) for number in numbers}
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        if received:
            signal.raise_signal(received[0])


def describe(error: BaseException) -> str | None:
    """One sentence for an expected failure; None for an unexpected one, whose traceback should be seen."""
    if isinstance(error, WriteFailed):
        return str(error)
    if isinstance(error, jax.errors.JaxRuntimeError) and "RESOURCE_EXHAUSTED" in str(error):
        requested = re.search(r"allocate (\d+) bytes", str(error))
        amount = f" ({format_bytes(int(requested.group(1)))} requested)" if requested else ""
        return f"the device ran out of memory{amount}; {OUT_OF_MEMORY_ADVICE}."
    if isinstance(error, OSError):
        return _os_error_sentence(error)
    if _is_disk_full(error):
        return f"the disk is full: {first_line(error)}"
    return None


SIGNAL_EXIT_CODES = (128 + signal.SIGINT, 128 + signal.SIGTERM)
"""The exit codes of a command stopped by Ctrl-C or SIGTERM."""


def exit_process(code: int) -> NoReturn:
    """Ends the process with a command's exit code `code`; after a signal, without finalizing the interpreter.

    JAX compiles in a thread of its own, and the main thread's wait for it takes signals: a
    Ctrl-C or SIGTERM there leaves the compilation running, and finalizing the interpreter under
    it crashes (SIGSEGV, exit 139 instead of 130 or 143). The commands have closed their files
    by then, so there is nothing left for the finalization to do.
    """
    if code in SIGNAL_EXIT_CODES:
        if jax.distributed.is_initialized():  # What the skipped atexit handler does: leave the coordination service.
            jax.distributed.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def report(error: BaseException, debug: bool, hint: str = "") -> int:
    """Prints `error: <sentence> <hint>` (the hint: what to do next) and returns exit code 1.

    Re-raises what `describe` does not know, and everything with `debug`.
    """
    sentence = describe(error)
    if debug or sentence is None:
        raise error
    print(f"error: {sentence}" + (f" {hint}" if hint else ""), file=sys.stderr)
    return 1


def close_all(closers: Iterable[Callable[[], None]], failing: BaseException | None = None) -> None:
    """Calls every closer, then raises the first error one of them raised.

    Args:
      closers: what to close, in order.
      failing: the error that ends the block being closed, if any. When it is a failed write,
        closing (which writes the rest to the same disk) would only fail again and hide it,
        so the closers' errors are dropped; any other error leaves them to propagate.
    """
    errors = []
    for close in closers:
        try:
            close()
        except Exception as error:  # noqa: BLE001 - the first one is raised below.
            errors.append(error)
    if errors and not (failing is not None and (isinstance(failing, (WriteFailed, OSError)) or _is_disk_full(failing))):
        raise errors[0]


COMPILATION_CACHE_WARNING = re.compile(r"Error (reading|writing) persistent compilation cache entry")
"""JAX's warning when an entry of the persistent compilation cache cannot be read (it then compiles the program) or written."""


def _one_line_cache_warnings(previous: Callable) -> Callable:
    """A `warnings.showwarning` that prints JAX's compilation-cache warnings as one line and passes the rest to `previous`."""

    def show(message, category, filename, lineno, file=None, line=None):
        matched = COMPILATION_CACHE_WARNING.match(str(message))
        if not matched:
            return previous(message, category, filename, lineno, file, line)
        folder = jax.config.jax_compilation_cache_dir
        if folder and Path(folder).exists() and not Path(folder).is_dir():
            print(f"warning: {message}; the compilation cache {folder} is a file, not a folder, so no program is kept: "
                  "move that file away, set JAX_COMPILATION_CACHE_DIR to a folder, or pass --no-compilation-cache.", file=sys.stderr)
            return None
        if matched.group(1) == "writing":
            print(f"warning: {message}; the run goes on, and the next one compiles this program again.", file=sys.stderr)
            return None
        # JAX does not replace a damaged entry, so the warning would come back at every run.
        print(f"warning: {message}; the program is compiled instead, at every run until {folder} is deleted.", file=sys.stderr)

    return show


class _DropLibraryNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return False


def _is_noise(exception_type: type, value: BaseException) -> bool:
    return isinstance(value, RuntimeError) and str(value) == "Event loop is closed"


@contextlib.contextmanager
def quiet_library_noise(debug: bool = False) -> Iterator[None]:
    """Silences orbax's, tensorstore's and asyncio's error logs and their background threads' tracebacks; JAX's cache warnings take one line.

    What they report also reaches the main thread as the exception that `describe` turns
    into a sentence; with `debug` nothing is silenced.
    """
    if debug:
        yield
        return
    loggers = [logging.getLogger(name) for name in ("absl", "asyncio")]
    drop = _DropLibraryNoise()
    previous_hooks = (sys.excepthook, threading.excepthook, sys.unraisablehook)
    previous_showwarning = warnings.showwarning
    warnings.showwarning = _one_line_cache_warnings(previous_showwarning)
    sys.excepthook = lambda kind, value, trace: None if _is_noise(kind, value) else previous_hooks[0](kind, value, trace)
    threading.excepthook = lambda hook_args: None if _is_noise(hook_args.exc_type, hook_args.exc_value) else previous_hooks[1](hook_args)
    sys.unraisablehook = lambda hook_args: None if _is_noise(hook_args.exc_type, hook_args.exc_value) else previous_hooks[2](hook_args)
    for logger in loggers:
        logger.addFilter(drop)
    try:
        yield
    finally:
        for logger in loggers:
            logger.removeFilter(drop)
        sys.excepthook, threading.excepthook, sys.unraisablehook = previous_hooks
        warnings.showwarning = previous_showwarning
