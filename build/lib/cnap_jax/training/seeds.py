"""`vmap_seeds(fn)`: one compiled program over several seeds, for training and evaluation alike."""

from __future__ import annotations

from collections.abc import Callable

import jax


def vmap_seeds(fn: Callable) -> Callable:
    """`jax.vmap(fn)` over the leading seed axis of every argument, for any number of seeds.

    One seed is run unbatched and given its seed axis afterwards: XLA compiles MJX physics
    under a batch axis of size 1 into a program 2.6x slower on CPU (14% on an H200) than the
    same physics unbatched, while two or more seeds cost no more than as many envs.
    """
    batched = jax.vmap(fn)

    def over_seeds(*args):
        if {leaf.shape[0] for leaf in jax.tree.leaves(args)} != {1}:
            return batched(*args)
        return jax.tree.map(lambda leaf: leaf[None], fn(*jax.tree.map(lambda leaf: leaf[0], args)))

    return over_seeds
