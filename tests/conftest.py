"""Settings and fixtures shared by every test process."""

import functools
import importlib.util
import os
import shutil
import sys
import tempfile
from pathlib import Path

# pytest runs two worker processes (see pyproject.toml); on a GPU machine the first would
# otherwise reserve most of the device's memory and leave the second none.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# One persistent compilation cache for the whole session: the main process makes it, and the
# pytest workers, the training processes that tests start and the notebooks' kernels inherit it.
# The tests compile the same tiny programs again and again (a new trainer, resuming, another
# command on the same run); XLA's cached executable is the one it would compile again, so the
# cache changes no result. A cache the user set is used as it is, and kept.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="cnap_jax_tests_xla_cache_")
    os.environ["CNAP_JAX_TESTS_OWN_CACHE"] = os.environ["JAX_COMPILATION_CACHE_DIR"]
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# The tests' programs are tiny, so compiling them is most of the suite's time, and LLVM's
# optimization passes much of the compiling: without them the suite takes about a quarter less
# (benchmarks/RESULTS.md). It is the same program, rounded differently where LLVM would have
# contracted or vectorized, so the bit-for-bit guard of the recorded parameters
# (test_reference_params.py) trains in a process of its own under the user's flags, which the
# main process keeps for it.
if "CNAP_JAX_TESTS_USER_XLA_FLAGS" not in os.environ:
    os.environ["CNAP_JAX_TESTS_USER_XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "")
    if "xla_backend_optimization_level" not in os.environ["CNAP_JAX_TESTS_USER_XLA_FLAGS"]:
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

from tiny_runs import ReferenceRun, tiny_config, train_reference_run, train_two_seeds  # noqa: E402

# Read again in case something imported jax before this file set the environment.
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
jax.config.update("jax_persistent_cache_min_entry_size_bytes", int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))

EXPERIMENTS = Path(__file__).parents[1] / "experiments"


def pytest_unconfigure(config):
    """The main process removes the cache it made, once the workers have ended."""
    own = os.environ.get("CNAP_JAX_TESTS_OWN_CACHE")
    if own and "PYTEST_XDIST_WORKER" not in os.environ and own == os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        shutil.rmtree(own, ignore_errors=True)


SHARED_RUNS = ("reference_run", "tiny_mountaincar_run")
"""Session fixtures that train: the modules that use one run in the same worker, which trains it once."""


LONGEST_FIRST = (
    "tiny_mountaincar_run", "reference_run", "tests/test_cnap.py", "tests/test_mujoco_envs.py", "tests/test_parallel.py",
    "tests/test_notebooks.py", "tests/test_reference_params.py", "tests/test_chunked.py", "tests/test_pretrain.py",
)
"""The groups that take longest, longest first (about 110 s down to 35 s each on a 2-core CPU): handed
out first, so that neither worker starts a long group as the other finishes. The order changes
only the suite's wall time."""


def pytest_collection_modifyitems(config, items):
    """Groups the tests for pytest-xdist's `--dist loadgroup` (pyproject.toml): a whole module per
    worker, as `loadfile` would, but every module that uses one of `SHARED_RUNS` with the others
    that use it; the groups of `LONGEST_FIRST` come first (pyproject's `--no-loadscope-reorder`
    keeps this order)."""
    modules: dict[str, list] = {}
    for item in items:
        modules.setdefault(item.nodeid.split("::")[0], []).append(item)
    groups: dict[str, list] = {}
    for module, module_items in modules.items():
        used = {name for item in module_items for name in getattr(item, "fixturenames", ())}
        group = next((name for name in SHARED_RUNS if name in used), module)
        for item in module_items:
            item.add_marker(pytest.mark.xdist_group(group))
        groups.setdefault(group, []).extend(module_items)
    rank = {group: index for index, group in enumerate(LONGEST_FIRST)}
    ordered = sorted(groups, key=lambda group: rank.get(group, len(rank)))
    items[:] = [item for group in ordered for item in groups[group]]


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


@pytest.fixture
def few_bootstrap_replications(monkeypatch):
    """`cnap_jax.stats`' intervals from 200 bootstrap replications: rliable's default takes seconds per interval."""
    from cnap_jax import stats  # Here only: rliable takes seconds to import.

    for name in ("mean", "iqm", "probability_of_improvement"):
        monkeypatch.setattr(stats, name, functools.partial(getattr(stats, name), reps=200))


@pytest.fixture
def env_registry(monkeypatch):
    """Lets a test add envs and change builders with `register_env`: the builders, the cores built so far and the added names are restored after it."""
    from cnap_jax import config, envs

    monkeypatch.setattr(envs, "_BUILDERS", dict(envs._BUILDERS))
    monkeypatch.setattr(envs, "_CORES", dict(envs._CORES))
    monkeypatch.setattr(config, "_ADDED_ENVS", dict(config._ADDED_ENVS))
