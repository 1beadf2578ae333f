"""Holds the lock of the run folder argv[1], prints "held", then sleeps until killed."""

import sys
import time

from cnap_jax.runs.run_lock import hold_run_folder

with hold_run_folder(sys.argv[1]):
    print("held", flush=True)
    time.sleep(600)
