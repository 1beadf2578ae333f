"""The records the training loop carries and passes between its scan bodies, and how a batch is cut into minibatches."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import optax

from cnap_jax.agents.networks import Params
from cnap_jax.envs import EnvState
from cnap_jax.training.normalization import RewardScaler, RunningMeanStd

Metrics = dict[str, jax.Array]


@flax.struct.dataclass
class TrainState:
    """Everything a training run carries from one update to the next.

    Attributes:
      params: agent parameters.
      opt_state: optimizer state.
      obs_stats: running observation statistics, `[O]`.
      reward_scaler: running return statistics and per-env discounted returns `[B]`.
      env_state: the batched environments, leading axis `[B]`.
      key: PRNG key of the run.
      update: `[]` int32, updates done so far.
    """

    params: Params
    opt_state: optax.OptState
    obs_stats: RunningMeanStd
    reward_scaler: RewardScaler
    env_state: EnvState
    key: jax.Array
    update: jax.Array


@flax.struct.dataclass
class RolloutStep:
    """One step of all envs, `[B, ...]` (a rollout stacks them to `[T, B, ...]`).

    Attributes:
      obs: `[B, O]` normalized observation acted on.
      agent_key: `[B, 2]` the key the agent acted with, so the update replays the same network.
      bins: `[B, D]` int32 chosen bins.
      log_prob: `[B]` log-probability of `bins` at acting time.
      value: `[B]` V(obs) at acting time.
      next_obs: `[B, O]` normalized observation reached, before auto-reset.
      reward: `[B]` (scaled) reward.
      terminated: `[B]` bool, next_obs is terminal.
      done: `[B]` bool, the episode ended (terminated or truncated).
      completed_return: `[B]` undiscounted return of an episode that ended here, else 0.
      completed_length: `[B]` int32 length of an episode that ended here, else 0.
      agent_aux: agent diagnostics `[B]` each.
    """

    obs: jax.Array
    agent_key: jax.Array
    bins: jax.Array
    log_prob: jax.Array
    value: jax.Array
    next_obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    done: jax.Array
    completed_return: jax.Array
    completed_length: jax.Array
    agent_aux: Metrics


@flax.struct.dataclass
class Batch:
    """A flat batch of training samples `[M, ...]` for the PPO update."""

    obs: jax.Array
    agent_key: jax.Array
    bins: jax.Array
    log_prob: jax.Array
    value: jax.Array
    next_obs: jax.Array
    advantage: jax.Array
    target: jax.Array


@flax.struct.dataclass
class OptimizationState:
    """What `minibatch_step` carries: parameters, optimizer state and a key."""

    params: Params
    opt_state: optax.OptState
    key: jax.Array


def shuffled_minibatches(key: jax.Array, batch: Any, num_minibatches: int, minibatch_size: int) -> Any:
    """`batch`'s leaves `[N, ...]` in a random order, cut into `[num_minibatches, minibatch_size, ...]`.

    The rows beyond `num_minibatches * minibatch_size` of the shuffled order are left out.
    """
    size = jax.tree.leaves(batch)[0].shape[0]
    permutation = jax.random.permutation(key, size)[: num_minibatches * minibatch_size]
    return jax.tree.map(lambda x: x[permutation].reshape((num_minibatches, minibatch_size) + x.shape[1:]), batch)
