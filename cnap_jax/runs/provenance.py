"""What a result was made with: this process's machine and the code's commit, as run folders and experiment stores record them."""

from __future__ import annotations

import subprocess
from pathlib import Path

import jax

CHECKOUT = Path(__file__).resolve().parents[2]
"""The folder above the package: a git checkout when the package runs from one (editable install or source tree)."""


def code_version(checkout: Path = CHECKOUT) -> str:
    """`git`'s short commit of `checkout`, `+changes` if its tracked files differ from it.

    `unknown` where `checkout` is not the top of a git checkout (an installed wheel, or a copy
    without `.git`), so that a package installed inside another repository's tree does not
    report that repository's commit.
    """
    def git(*command: str) -> str:
        return subprocess.run(["git", *command], cwd=checkout, capture_output=True, text=True, check=True).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != checkout.resolve():
            return "unknown"
        return git("rev-parse", "--short", "HEAD") + ("+changes" if git("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine() -> dict[str, str]:
    """This process's jax version, first device and code commit, as eval.json and processes.jsonl record them."""
    return {"jax": jax.__version__, "device": jax.devices()[0].device_kind, "code": code_version()}
