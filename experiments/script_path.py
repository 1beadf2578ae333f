"""Imported first by the scripts of this folder, so that `mujoco.py` here does not shadow the mujoco package.

Python puts a script's folder first on `sys.path`; this removes it again before anything
imports mujoco (brax and `cnap_jax.envs` do).
"""

import sys
from pathlib import Path

FOLDER = Path(__file__).resolve().parent
sys.path[:] = [entry for entry in sys.path if Path(entry or ".").resolve() != FOLDER]
