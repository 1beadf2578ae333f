"""Running observation normalization and reward scaling, as VecNormalize does.

The statistics are pytrees that live in the train state, are updated inside the jitted
rollout and travel with checkpoints.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from cnap_jax.config import NormalizationConfig

_EPSILON = 1e-8


@flax.struct.dataclass
class RunningMeanStd:
    """Running mean and variance of a stream of batches (parallel Welford update).

    Attributes:
      mean: `[...]` running mean, the shape of one sample.
      var: `[...]` running (population) variance.
      count: `[]` number of samples seen; starts at a tiny value, as VecNormalize does,
        so that the first update is well defined.
    """

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, shape: tuple[int, ...] = ()) -> RunningMeanStd:
        return cls(
            mean=jnp.zeros(shape, jnp.float32),
            var=jnp.ones(shape, jnp.float32),
            count=jnp.asarray(1e-4, jnp.float32),
        )

    def update(self, batch: jax.Array) -> RunningMeanStd:
        """Folds a batch `[B, ...]` into the statistics."""
        batch_mean = jnp.mean(batch, axis=0)
        batch_var = jnp.var(batch, axis=0)
        batch_count = jnp.asarray(batch.shape[0], jnp.float32)
        total = self.count + batch_count
        delta = batch_mean - self.mean
        mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        return RunningMeanStd(mean=mean, var=m2 / total, count=total)

    def normalize(self, x: jax.Array, clip: float) -> jax.Array:
        """Standardizes `x` with the running statistics and clips to `[-clip, clip]`."""
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + _EPSILON), -clip, clip)


@flax.struct.dataclass
class RewardScaler:
    """Divides rewards by the running std of the discounted return (VecNormalize's `ret_rms`).

    Attributes:
      discounted_return: `[B]` per-env discounted return of the current episode.
      return_stats: running statistics of `discounted_return`, scalar shape.
    """

    discounted_return: jax.Array
    return_stats: RunningMeanStd

    @classmethod
    def create(cls, num_envs: int) -> RewardScaler:
        return cls(discounted_return=jnp.zeros((num_envs,), jnp.float32), return_stats=RunningMeanStd.create())

    def update_and_scale(
        self, reward: jax.Array, done: jax.Array, gamma: float, clip: float
    ) -> tuple[RewardScaler, jax.Array]:
        """Updates the statistics with one step of rewards and returns them scaled.

        Args:
          reward: `[B]` raw rewards of the step.
          done: `[B]` whether the step ended the episode (termination or truncation).
          gamma: discount of the return whose std is tracked.
          clip: scaled rewards are clipped to `[-clip, clip]`.

        Returns:
          The updated scaler and the `[B]` scaled rewards.
        """
        discounted_return = self.discounted_return * gamma + reward
        return_stats = self.return_stats.update(discounted_return)
        scaled = jnp.clip(reward / jnp.sqrt(return_stats.var + _EPSILON), -clip, clip)
        discounted_return = jnp.where(done, 0.0, discounted_return)
        return RewardScaler(discounted_return=discounted_return, return_stats=return_stats), scaled


def normalize_observations(stats: RunningMeanStd, obs: jax.Array, config: NormalizationConfig) -> jax.Array:
    """Observations as the agent sees them: standardized and clipped, or unchanged."""
    return stats.normalize(obs, config.clip) if config.observations else obs
