"""Copying results from the accelerator to the host."""

from __future__ import annotations

from typing import Any

import jax


def to_host(tree: Any) -> Any:
    """`jax.device_get(tree)`, once every array of `tree` is computed.

    Why not `jax.device_get` alone: on a 2-core CPU (jax 0.10.2), copying the output of a
    seed-vmapped MJX program to the host while that program still runs never returns, and
    waiting for the program first avoids it. Seen with humanoid at 2 or more seeds.
    """
    return jax.device_get(jax.block_until_ready(tree))
