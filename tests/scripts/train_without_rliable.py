"""Runs `experiments/parallel_regime.py train` with no agents in RUNS_DIR (argv[1]); fails if that imported rliable.

The GPU machine has no rliable: only `report` may import cnap_jax.stats.
"""

import importlib.util
import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"

spec = importlib.util.spec_from_file_location("script", EXPERIMENTS / "parallel_regime.py")
script = importlib.util.module_from_spec(spec)
sys.modules["script"] = script  # Its dataclasses look their module up there.
spec.loader.exec_module(script)
script.train(script.Args(command="train", agents=(), runs_dir=Path(sys.argv[1])))
assert "rliable" not in sys.modules, "rliable imported"
