"""A lower bound of a training program's device memory, checked before anything is compiled.

Compiling an oversized program takes long and ends in XLA's `RESOURCE_EXHAUSTED`; most of
its memory is predictable from the settings alone. A rollout holds every transition of the
batch (observations before and after each step, bins, a key and a few scalars per
environment step) and the update shuffles a copy of it; CNAP's minibatch step embeds every
node of each sample's planning tree. What remains (parameters, optimizer state, the
environments' own state) is not counted, so the bound can only be too low: a run it refuses
cannot fit.
"""

from __future__ import annotations

import os

import jax

from cnap_jax.agents.samplers import tree_width
from cnap_jax.config import ConfigError
from cnap_jax.failures import format_bytes
from cnap_jax.training.loop import Trainer

BYTES_PER_VALUE = 4
"""float32 and int32."""
SCALARS_PER_TRANSITION = 10
"""The agent key (2), log-probability, value, reward, termination, end of episode, return and length of a finished one, and one
for the agent's diagnostics (CNAP records two, PPO none: a scalar off either way, against 2 x O + D more)."""


def rollout_bytes(trainer: Trainer) -> int:
    """The transitions of one rollout of all seeds, and the shuffled copy the update makes."""
    config = trainer.config
    per_step = 2 * trainer.env.observation_size + trainer.env.action_spec.dim + SCALARS_PER_TRANSITION
    return 2 * config.num_seeds * config.ppo.batch_size * per_step * BYTES_PER_VALUE


def minibatch_bytes(trainer: Trainer) -> int:
    """CNAP's planning trees of one minibatch of all seeds: every node's embedding, forward and backward; 0 for PPO."""
    config = trainer.config
    if config.agent.kind != "cnap":
        return 0
    width = tree_width(config.agent, trainer.env.action_spec.dim)
    nodes = sum(width**depth for depth in range(config.agent.gnn_steps + 1))
    per_node = config.agent.embedding_size + config.agent.transition_hidden_size
    return 2 * config.num_seeds * config.ppo.minibatch_size * nodes * per_node * BYTES_PER_VALUE


def device_memory_bytes() -> int:
    """The memory of one device: what XLA may allocate on an accelerator, the machine's RAM on CPU."""
    stats = jax.local_devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def check_fits(trainer: Trainer, num_devices: int = 1) -> None:
    """Raises ConfigError when the rollout or CNAP's minibatch alone cannot fit the devices, naming what to lower."""
    available = device_memory_bytes() * num_devices
    device = f"{num_devices} {jax.devices()[0].device_kind} device(s)"
    rollout, minibatch = rollout_bytes(trainer), minibatch_bytes(trainer)
    if rollout > available:
        raise ConfigError(
            f"a rollout of these settings needs at least {format_bytes(rollout)}, more than the {format_bytes(available)} "
            f"of {device}; lower --num-envs or --unroll-length (or --seeds)."
        )
    if minibatch > available:
        raise ConfigError(
            f"CNAP's planning trees of one minibatch need at least {format_bytes(minibatch)}, more than the "
            f"{format_bytes(available)} of {device}; raise --minibatches or lower --neighbours or --gnn-steps."
        )
