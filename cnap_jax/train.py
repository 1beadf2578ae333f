"""`python -m cnap_jax.train`: the training command (`cnap_jax.cli`); the loop is `cnap_jax.training.loop`."""

from typing import NoReturn

from cnap_jax.cli import main
from cnap_jax.failures import exit_process


def run() -> NoReturn:
    """The `cnap-train` command: `main` on the command line's arguments, then the process ends with its exit code."""
    exit_process(main())


if __name__ == "__main__":
    run()
