"""What every environment is: an unbatched functional core (`EnvCore`) with a box of actions (`Box`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class Box:
    """Continuous action space: the box [low, high] in R^D.

    Attributes:
        low: [D] float32, lower bound of each action dimension (read-only).
        high: [D] float32, upper bound of each action dimension (read-only).
    """

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self):
        # Frozen fields holding writeable arrays could still change under a jit cache keyed on
        # them; read-only float32 copies make equality and hashing by value sound.
        for field in ("low", "high"):
            bound = np.array(getattr(self, field), dtype=np.float32).reshape(-1)
            bound.setflags(write=False)
            object.__setattr__(self, field, bound)
        if self.low.shape != self.high.shape or np.any(self.low > self.high):
            raise ValueError(f"Box needs low <= high of one shape, got {self.low} and {self.high}.")

    @property
    def dim(self) -> int:
        """D, the number of action dimensions."""
        return self.low.shape[0]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Box):
            return NotImplemented
        return np.array_equal(self.low, other.low) and np.array_equal(self.high, other.high)

    def __hash__(self) -> int:
        return hash((self.low.tobytes(), self.high.tobytes()))



@dataclasses.dataclass(frozen=True)
class EnvCore:
    """One unbatched environment without time limit: pure functions of one env's state.

    Attributes:
        reset: key [2] uint32 -> (inner, obs [O] float32), a random initial state.
        step: (inner, action [D] float32 within `action_spec`) ->
            (inner, obs [O], reward [] float32, terminated [] bool).
        action_spec: the actions `step` accepts.
        default_episode_length: the time limit of the reference implementation.
        clips_actions: `step` accepts any action and clips only what the physics needs, as its
            reference does (MountainCar charges gymnasium's cost on the raw action); else
            `VectorEnv` clips actions to `action_spec` first.
    """

    reset: Callable[[jax.Array], tuple[Any, jax.Array]]
    step: Callable[[Any, jax.Array], tuple[Any, jax.Array, jax.Array, jax.Array]]
    action_spec: Box
    default_episode_length: int
    clips_actions: bool = False
