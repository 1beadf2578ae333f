"""`python -m cnap_jax.train` with one env's MJX solver settings replaced, to see what they cost and change.

`benchmarks/physics_solver.py` times the physics alone; this trains (or resumes) a run with
other solver settings, so that its speed and returns compare with a run of the env as
cnap_jax builds it. The override lasts for this process only: resume such a run through this
script again, with the same settings.

  python benchmarks/solver_training.py --iterations 4 --ls-iterations 4 -- \
      --env halfcheetah --preset paper --seeds 5 --num-envs 32 --unroll-length 64 --out runs/solver
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Annotated

import tyro

from cnap_jax import cli, envs


@dataclasses.dataclass(frozen=True)
class Args:
    """Solver override settings; the arguments after `--` go to `cnap_jax.train`."""

    train_args: Annotated[tuple[str, ...], tyro.conf.Positional]
    """Arguments of `python -m cnap_jax.train` (its --env is the env whose solver is replaced)."""
    iterations: int = 4
    """MJX `opt.iterations`: Newton iterations per physics step."""
    ls_iterations: int = 4
    """MJX `opt.ls_iterations`: line-search steps per iteration."""


def main(args: Args) -> int:
    env = args.train_args[args.train_args.index("--env") + 1]
    options = {"opt.iterations": args.iterations, "opt.ls_iterations": args.ls_iterations}
    envs.register_env(env, functools.partial(envs.brax_core, env, options))
    print(f"{env}: MJX solver {options}", flush=True)
    return cli.main(list(args.train_args))


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(Args)))
