"""Ctrl-C while jax compiles, then `exit_process`: the process must end with 130, not crash.

Prints how long the compilation had run when the signal arrived; exits 3 if the compilation
ended first (the test would then test nothing).
"""

import os
import signal
import sys
import threading
import time

import jax
import jax.numpy as jnp

from cnap_jax.failures import exit_process


def long_to_compile(x):
    for step in range(600):
        x = jnp.tanh(x @ x.T + step) * jnp.sin(x)
    return x


signal.signal(signal.SIGINT, signal.default_int_handler)  # A pytest-xdist worker's children inherit SIGINT ignored.
lowered = jax.jit(long_to_compile).lower(jnp.ones((8, 8)))
threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT)).start()
start = time.perf_counter()
try:
    lowered.compile()
except KeyboardInterrupt:
    print(f"interrupted {time.perf_counter() - start:.1f} s into the compilation", flush=True)
    exit_process(128 + signal.SIGINT)
print(f"compiled in {time.perf_counter() - start:.1f} s, before the signal", flush=True)
sys.exit(3)
