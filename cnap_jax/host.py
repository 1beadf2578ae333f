"""Copying results from the accelerator to the host."""

from __future__ import annotations

from typing import Any

import jax


def to_host(tree: Any) -> Any:
    """`jax.device_get(tree)`, once every array of `tree` is computed.

    The one place where training programs' outputs reach the host. It was written against
    CPU hangs at the first host copy of seed-vmapped MJX programs (jax 0.10.2, 2-core CPU);
    their cause turned out to be the batched QR of the orthogonal initializer
    (`cnap_jax.networks.orthogonal`), and waiting first does not prevent them.
    """
    return jax.device_get(jax.block_until_ready(tree))
