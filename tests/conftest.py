"""Settings and fixtures shared by every test process."""

import importlib.util
import os
import sys
from pathlib import Path

# pytest runs two worker processes (see pyproject.toml); on a GPU machine the first would
# otherwise reserve most of the device's memory and leave the second none.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import pytest  # noqa: E402

from tiny_runs import ReferenceRun, tiny_config, train_reference_run, train_two_seeds  # noqa: E402

EXPERIMENTS = Path(__file__).parents[1] / "experiments"


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory) -> ReferenceRun:
    """The tiny MountainCar run of the training CLI (`tiny_runs.TINY_ARGS`), trained once per test process.

    Tests that change its run folder copy it first.
    """
    return train_reference_run(tmp_path_factory.mktemp("reference"))


@pytest.fixture(scope="session")
def tiny_mountaincar_run():
    """`(trainer, (states, metrics))` of `tiny_runs.tiny_config()` trained for two seeds under `jax.vmap`."""
    return train_two_seeds(tiny_config())


@pytest.fixture(scope="session")
def load_experiment():
    """`load(name)`: the script `experiments/NAME.py`, executed afresh as the module `experiments_NAME`."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"experiments_{name}", EXPERIMENTS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # Its dataclasses look their module up there.
        spec.loader.exec_module(module)
        return module

    return load
