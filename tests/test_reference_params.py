"""Bit-for-bit guard: tiny MountainCar PPO and CNAP runs end with the same parameters as when recorded.

A refactor or a speed change that keeps behaviour must keep these SHA-256s; one that changes
behaviour on purpose records the new ones here, and says why in its commit. The hashes are
of the CPU build of the pinned jax (`pyproject.toml`) under XLA's default flags; other
backends round differently, and so do CPUs of other instruction sets, since XLA compiles for the
host's (the hashes change with `--xla_cpu_max_isa`): each run has one hash per kind of host seen. The runs (tests/scripts/reference_params.py) train in a process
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
# jax 0.10.2, CPU. The first of each pair on the hosts of 2026-12-14 to 18: PPO's recorded at 24bbc0f, unchanged by
# the ablation options of 6799191; CNAP's at e7d9e7f, when its transition pre-training stopped reusing a key. The
# second at 8f9fa1d's code on an AMD EPYC with AVX-512 (avx512_bf16, avx512_vnni, avx512_vp2intersect), 2026-12-25.
RECORDED = {
    "ppo": (
        "f27c7c031787ac6e5778e0e3f525294f185bd441c0517edaf8347bf8ea46f90e",
        "ac48042c767dfc361e209b7f5795fb69665d402572763e5fda4b320a5e8bb2bb",
    ),
    "cnap": (
        "7314f689c8bde72bc0f04152693897afc7ab6c2a35c40718a5858518f1aea02b",
        "89e73a5f5ef817aac4db139c905bf81a2e0824ec502e47dec00683c5277a9540",
    ),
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
    assert hashes[name] in RECORDED[name], (
        f"{name}'s final parameters hash to {hashes[name]}, none of the recorded ones. Either the change alters "
        "training, or this host's instruction set is a new kind (lscpu): then run tests/scripts/reference_params.py "
        "here at the parent commit, and record its hashes if they equal this one's."
    )
