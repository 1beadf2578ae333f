"""Runs `python -m cnap_jax.train ARGS...` with one step failing on one process of a multi-host run.

Usage: fail_on_one_process.py STEP PROCESS ARGS...; STEP is `check_fits` (the memory check
raises ConfigError, before anything compiles) or `log_updates` (writing the third chunk's
metrics fails as on a full disk).
"""

import errno
import sys

import jax

from cnap_jax import cli
from cnap_jax.config import ConfigError
from cnap_jax.training.metrics_log import RunLogger

step, failing_process, argv = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
calls = []


def fail_on_one_process(original, error):
    def step_that_fails(*args, **kwargs):
        calls.append(step)
        # jax.process_index() only here: the command initializes jax.distributed first.
        if jax.process_index() == failing_process and (step == "check_fits" or len(calls) == 3):
            raise error
        return original(*args, **kwargs)
    return step_that_fails


if step == "check_fits":
    cli.check_fits = fail_on_one_process(cli.check_fits, ConfigError("the devices are too small (injected)."))
else:
    RunLogger.log_updates = fail_on_one_process(RunLogger.log_updates, OSError(errno.ENOSPC, "No space left on device"))
raise SystemExit(cli.main(argv))
