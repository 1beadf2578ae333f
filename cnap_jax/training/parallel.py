"""Training on several devices: environments sharded over a mesh, or seeds placed per device.

One code path for any number of devices: a run is the same jitted, seed-vmapped program as on
one device, with `jax.sharding` annotations on its inputs and outputs, and XLA partitions it.

* `data` mode: the environments (and everything with their batch axis: env state, per-env
  RNG keys, the reward scaler's per-env returns) are split along the mesh's one axis;
  parameters, optimizer state and normalizer statistics are replicated. The gradient of the
  global minibatch and the statistics of the global batch are reduced across devices by the
  partitioned program, so a run on n devices computes what the run on one device computes.
* `seeds` mode: independent seeds (a sweep) are placed on different devices; nothing is
  communicated.

A single device is the mesh of size 1. Several hosts: call `initialize_distributed()` first
(every process runs the same command), then the mesh spans every host's devices. Every process
computes; process 0 alone writes the run folder (`is_writer`), arrays come to the host through
`to_host`, which gathers what other processes hold, and the steps that may fail on one process
alone (the checks, loading, the run folder's files and logs) run in `failing_together`, so that
all of them stop. A failure inside a collective (a checkpoint that one process fails to write)
still leaves the others waiting, until jax's coordination service times out.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable, Iterator
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from cnap_jax.config import ConfigError
from cnap_jax.training.loop import Trainer
from cnap_jax.training.records import Metrics, TrainState
from cnap_jax.training.seeds import vmap_seeds

DEVICE_AXIS = "devices"
MODES = ("data", "seeds")


def initialize_distributed() -> bool:
    """Joins a multi-host run described by the standard environment variables.

    `JAX_COORDINATOR_ADDRESS` (host:port of process 0), `JAX_NUM_PROCESSES` and
    `JAX_PROCESS_ID`; cluster launchers that jax detects by itself (SLURM, for instance)
    need only `JAX_COORDINATOR_ADDRESS` unset and `CNAP_DISTRIBUTED=1`. Returns whether a
    distributed run was initialized.
    """
    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address:
        jax.distributed.initialize(
            coordinator_address=address,
            num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
            process_id=int(os.environ["JAX_PROCESS_ID"]),
        )
        return True
    if os.environ.get("CNAP_DISTRIBUTED") == "1":
        jax.distributed.initialize()
        return True
    return False


def is_writer() -> bool:
    """Whether this process writes the run folder: process 0 of a multi-host run, the only one otherwise."""
    return jax.process_index() == 0


def to_host(tree: Any) -> Any:
    """The training program's arrays in `tree` as NumPy arrays, whole on every process (gathered from every host)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    return multihost_utils.process_allgather(tree, tiled=True)


def gather_from_processes(value: np.ndarray) -> np.ndarray:
    """Every process's `value` `[...]` stacked by process index `[P, ...]`, on every process: a barrier too."""
    if jax.process_count() == 1:
        return value[None]
    return np.asarray(multihost_utils.process_allgather(value, tiled=False))


def gather_text(text: str, max_bytes: int = 4096) -> list[str]:
    """Every process's `text` (a path's bytes too; at most `max_bytes` of a multi-host run's), by process index."""
    if jax.process_count() == 1:
        return [text]
    encoded = os.fsencode(text)
    if len(encoded) > max_bytes:
        raise ValueError(f"{len(encoded)} bytes of text, more than the {max_bytes} that gather_text sends.")
    padded = np.zeros(max_bytes + 1, np.int32)  # The last entry holds the length.
    padded[:len(encoded)] = np.frombuffer(encoded, np.uint8)
    padded[-1] = len(encoded)
    return [os.fsdecode(bytes(row[:row[-1]].astype(np.uint8))) for row in gather_from_processes(padded)]


def local_arrays(tree: Any) -> Any:
    """`tree` as a program of this process alone can read it: itself with one process, `to_host(tree)` with several."""
    return tree if jax.process_count() == 1 else to_host(tree)


class OtherProcessFailed(Exception):
    """Another process of the multi-host run stopped with an error; its own output says which."""


@contextlib.contextmanager
def failing_together(stage: str) -> Iterator[None]:
    """Runs the block on every process; if it raises on any process of a multi-host run, it raises on all.

    The processes compute together, so one that stopped alone would leave the others waiting
    for it at their next collective. Here each raises instead: its own error, or
    `OtherProcessFailed` naming the first process that failed `stage`. The block's end is a
    barrier.
    """
    try:
        yield
    except BaseException:
        gather_from_processes(np.array(True))
        raise
    failed = np.flatnonzero(gather_from_processes(np.array(False)))
    if failed.size:
        raise OtherProcessFailed(f"process {failed[0]} of this run failed {stage}; its output says why.")


def make_mesh(num_devices: int = 0) -> Mesh:
    """A one-axis mesh over the first `num_devices` devices (0: all of them)."""
    devices = jax.devices()
    if num_devices < 0 or num_devices > len(devices):
        raise ConfigError(f"devices must lie in [0, {len(devices)}] (0: all); got {num_devices}.")
    chosen = devices[: num_devices or len(devices)]
    return Mesh(np.array(chosen), (DEVICE_AXIS,))


def check_divisible(trainer: Trainer, mesh: Mesh, mode: str) -> None:
    """Stops with one sentence when the work does not split evenly over the mesh."""
    if mode not in MODES:
        raise ConfigError(f"parallel mode must be one of {', '.join(MODES)}; got {mode!r}.")
    size = mesh.devices.size
    config = trainer.config
    if mode == "data" and config.ppo.num_envs % size:
        raise ConfigError(f"ppo.num_envs ({config.ppo.num_envs}) must be a multiple of the {size} devices.")
    if mode == "seeds" and config.num_seeds % size:
        raise ConfigError(f"num_seeds ({config.num_seeds}) must be a multiple of the {size} devices.")


def state_shardings(states: Any, mesh: Mesh, mode: str) -> Any:
    """Shardings for seed-stacked train states `[S, ...]` (shapes or arrays)."""
    if mode == "seeds":
        return jax.tree.map(lambda _: NamedSharding(mesh, PartitionSpec(DEVICE_AXIS)), states)
    replicated = NamedSharding(mesh, PartitionSpec())
    per_env = NamedSharding(mesh, PartitionSpec(None, DEVICE_AXIS))
    shardings = jax.tree.map(lambda _: replicated, states)
    return shardings.replace(
        env_state=jax.tree.map(lambda _: per_env, states.env_state),
        reward_scaler=shardings.reward_scaler.replace(discounted_return=per_env),
    )


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where the arrays of a seed-stacked training program live on a mesh."""

    states: Any
    """Shardings of the train states `[S, ...]`, one per leaf."""
    per_seed: NamedSharding
    """Sharding of arrays with only a leading seed axis `[S, ...]`: keys, metrics."""

    def jit_init(self, trainer: Trainer) -> Callable[[jax.Array], TrainState]:
        """`trainer.init_seeds` jitted to take seed keys `[S]` and return train states `[S, ...]` laid out this way."""
        return jax.jit(trainer.init_seeds, in_shardings=self.per_seed, out_shardings=self.states)


def make_layout(trainer: Trainer, keys: jax.Array, mesh: Mesh, mode: str) -> Layout:
    """The layout of the training program that starts from the seed keys `keys [S]`."""
    check_divisible(trainer, mesh, mode)
    states = jax.eval_shape(trainer.init_seeds, keys)
    per_seed = NamedSharding(mesh, PartitionSpec(DEVICE_AXIS) if mode == "seeds" else PartitionSpec())
    return Layout(states=state_shardings(states, mesh, mode), per_seed=per_seed)


def parallel_functions(
    trainer: Trainer, keys: jax.Array, mesh: Mesh, mode: str, num_updates: int
) -> tuple[Callable[[jax.Array], TrainState], Callable[[TrainState], tuple[TrainState, Metrics]]]:
    """Jitted `init(keys [S])` and `run(states)` (num_updates iterations) laid out on `mesh`.

    Metrics come back replicated in `data` mode and split by seed in `seeds` mode.
    """
    layout = make_layout(trainer, keys, mesh, mode)
    parallel_run = jax.jit(
        vmap_seeds(lambda s: trainer.run(s, num_updates)),
        in_shardings=(layout.states,),
        out_shardings=(layout.states, layout.per_seed),
        donate_argnums=0,
    )
    return layout.jit_init(trainer), parallel_run
