"""Sharded training on 4 virtual CPU devices equals training on one device."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parent / "scripts" / "parallel_devices.py"


def run_script(*args: str) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    completed = subprocess.run(
        [sys.executable, str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=600, check=True
    )
    return json.loads(completed.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def results():
    return run_script()


def test_four_virtual_devices(results):
    assert results["devices"] == 4
    assert results["shards"] == [[1], [4], [4]]
    assert results["finite_metrics"]


def test_data_parallel_equals_one_device(results):
    assert results["data_1_vs_4"] < 1e-5
    assert results["seeds_differ"] > 1e-3  # The comparison is not between identical seeds.


@pytest.mark.slow  # One more process, compiling the CLI's programs on 4 devices; the tests above check parallel_functions.
def test_cli_on_four_devices_equals_one_device():
    results = run_script("--cli")
    assert results["devices"] == 4 and results["seeds_differ"] > 1e-3
    assert results["cli_4_vs_1"] < 1e-5


def test_seed_sweep_equals_vmapped_seeds(results):
    assert results["sweep_vs_one"] < 1e-5
