"""Bit-for-bit guard: tiny MountainCar PPO and CNAP runs end with the same parameters as when recorded.

A refactor or a speed change that keeps behaviour must keep these SHA-256s; one that changes
behaviour on purpose records the new ones here, and says why in its commit. The hashes are
of the CPU build of the pinned jax (`pyproject.toml`) under XLA's default flags; other
backends round differently. The runs (tests/scripts/reference_params.py) train in a process
of their own, without the suite's compiler flag (tests/conftest.py).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

SCRIPT = Path(__file__).parent / "scripts" / "reference_params.py"
# Recorded at 24bbc0f (jax 0.10.2, CPU); unchanged by the ablation options of 6799191. CNAP's anew when its
# transition pre-training stopped reusing a key (the commit that changed this line).
RECORDED = {
    "ppo": "f27c7c031787ac6e5778e0e3f525294f185bd441c0517edaf8347bf8ea46f90e",
    "cnap": "7314f689c8bde72bc0f04152693897afc7ab6c2a35c40718a5858518f1aea02b",
}


@pytest.fixture(scope="module")
def hashes() -> dict:
    env = dict(os.environ, XLA_FLAGS=os.environ["CNAP_JAX_TESTS_USER_XLA_FLAGS"])
    completed = subprocess.run([sys.executable, str(SCRIPT)], env=env, capture_output=True, text=True, timeout=900)
    assert completed.returncode == 0, completed.stderr[-2000:]
    return json.loads(completed.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the hashes are the CPU backend's")
@pytest.mark.parametrize("name", sorted(RECORDED))
def test_final_parameters_are_bit_for_bit_the_recorded_ones(hashes, name):
    assert hashes[name] == RECORDED[name]
