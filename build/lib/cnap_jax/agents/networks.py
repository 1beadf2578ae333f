"""Agents: the interface the PPO loop trains, and the paper's PPO Baseline.

An agent is a pair of pure functions over one unbatched observation, vmapped by the caller:

* `init(key, observation_size, lane) -> params` (`lane`: which of the agent's variants
  these parameters are, for agents that train several side by side; see `CNAPNetwork`)
* `apply(params, obs [O], key) -> AgentOutput(logits [D, N], value [], aux)`

plus `auxiliary_loss`, a term added to the PPO loss (CNAP's transition model loss; zero
for the baseline), and `num_bins`, N, with which `acting` decodes the policy's bins. `key` is the per-transition randomness an agent may use to act (CNAP
samples its planning tree with it); the loop stores it so that the update evaluates
exactly the network that acted.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import orthogonal as flax_orthogonal

Params = Any


@flax.struct.dataclass
class AgentOutput:
    """What an agent computes for one observation.

    Attributes:
      logits: `[D, N]` logits of the factorized categorical policy.
      value: `[]` state-value estimate.
      aux: agent-specific diagnostics (scalars), averaged into `train/` metrics.
    """

    logits: jax.Array
    value: jax.Array
    aux: dict[str, jax.Array]


class Agent(Protocol):
    """The interface shared by the PPO Baseline and CNAP."""

    @property
    def num_bins(self) -> int:
        """N, bins per action dimension: the last axis of the logits, and the bins `acting` decodes to actions."""
        ...

    def init(self, key: jax.Array, observation_size: int, lane: jax.Array | int = 0) -> Params: ...

    def apply(self, params: Params, obs: jax.Array, key: jax.Array) -> AgentOutput: ...

    def auxiliary_loss(
        self, params: Params, obs: jax.Array, bins: jax.Array, next_obs: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """A loss on a minibatch of transitions `obs [M, O]`, `bins [M, D]`, `next_obs [M, O]`."""
        ...


def orthogonal(scale: float) -> nn.initializers.Initializer:
    """flax's orthogonal initializer, computed one matrix at a time under `jax.vmap`.

    Why: vmapped over seeds, flax's version is one batched LAPACK QR, which jax 0.10.2 runs
    through `ParallelBatchMap` on the CPU's intra-op thread pool from inside a program whose
    other operations occupy that pool; on the 2-core CPU, `jax.jit(vmap_seeds(trainer.init))`
    for swimmer with 5 seeds then never finished in 8 of 9 tries (every thread waiting, in
    `jax::QrFactorization`). One QR per seed gives the same matrices.
    """
    flax_init = flax_orthogonal(scale)

    def init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.Array:
        return jax.custom_batching.sequential_vmap(lambda k: flax_init(k, shape, dtype))(key)

    return init


class Encoder(nn.Module):
    """z: the paper's 3-layer tanh MLP from an observation `[O]` to an embedding `[k]`."""

    hidden_size: int
    embedding_size: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for width in (self.hidden_size, self.hidden_size, self.embedding_size):
            x = nn.tanh(nn.Dense(width, kernel_init=orthogonal(np.sqrt(2)))(x))
        return x


def pytorch_linear_init(fan_in: int) -> tuple[nn.initializers.Initializer, nn.initializers.Initializer]:
    """The kernel and bias initializers of torch.nn.Linear's default: both U(-1/sqrt(fan_in), 1/sqrt(fan_in)).

    PyTorch draws the weight with kaiming_uniform(a=sqrt(5)), whose bound is
    sqrt(6 / ((1 + a^2) fan_in)) = 1/sqrt(fan_in), and the bias with that same bound.
    """
    bound = 1.0 / np.sqrt(fan_in)
    uniform = lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound, bound)  # noqa: E731
    return uniform, uniform


class PolicyValueHeads(nn.Module):
    """Linear policy head (D*N logits) and linear value head on features `[..., F]`."""

    action_dim: int
    num_bins: int
    policy_init: str = "orthogonal"
    """'orthogonal' (gain 0.01, bias 0) or 'pytorch' (`pytorch_linear_init`)."""

    @nn.compact
    def __call__(self, features: jax.Array) -> tuple[jax.Array, jax.Array]:
        kernel_init, bias_init = (
            pytorch_linear_init(features.shape[-1])
            if self.policy_init == "pytorch"
            else (orthogonal(0.01), nn.initializers.zeros_init())
        )
        logits = nn.Dense(self.action_dim * self.num_bins, kernel_init=kernel_init, bias_init=bias_init, name="policy")(features)
        value = nn.Dense(1, kernel_init=orthogonal(1.0), name="value")(features)
        return logits.reshape(features.shape[:-1] + (self.action_dim, self.num_bins)), value[..., 0]


class BaselineNetwork(nn.Module):
    """The PPO Baseline: Encoder, then the heads read the embedding alone."""

    action_dim: int
    num_bins: int
    hidden_size: int
    embedding_size: int
    policy_init: str = "orthogonal"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        embedding = Encoder(self.hidden_size, self.embedding_size, name="encoder")(obs)
        return PolicyValueHeads(self.action_dim, self.num_bins, self.policy_init, name="heads")(embedding)


@dataclasses.dataclass(frozen=True)
class BaselineAgent:
    """The paper's PPO Baseline agent: CNAP without the executor."""

    action_dim: int
    num_bins: int
    hidden_size: int
    embedding_size: int
    policy_init: str = "orthogonal"
    """Init of the policy head (`PolicyValueHeads.policy_init`)."""

    @property
    def network(self) -> BaselineNetwork:
        return BaselineNetwork(self.action_dim, self.num_bins, self.hidden_size, self.embedding_size, self.policy_init)

    def init(self, key: jax.Array, observation_size: int, lane: jax.Array | int = 0) -> Params:
        del lane  # One variant.
        return self.network.init(key, jnp.zeros((observation_size,), jnp.float32))

    def apply(self, params: Params, obs: jax.Array, key: jax.Array) -> AgentOutput:
        del key  # The baseline is deterministic given the observation.
        logits, value = self.network.apply(params, obs)
        return AgentOutput(logits=logits, value=value, aux={})

    def auxiliary_loss(
        self, params: Params, obs: jax.Array, bins: jax.Array, next_obs: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        del params, obs, bins, next_obs, key
        return jnp.zeros((), jnp.float32), {}
