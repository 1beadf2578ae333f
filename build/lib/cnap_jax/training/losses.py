"""PPO losses: generalized advantage estimation and the clipped surrogate objective."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation with time-limit bootstrapping.

    `next_values[t]` is the value of the state the step `t` really reached (before any
    auto-reset), so an episode cut by the time limit still bootstraps from it, while a
    terminated one does not. The advantage recursion stops at every episode boundary.

    Args:
      rewards: `[T, B]` rewards.
      values: `[T, B]` V(s_t).
      next_values: `[T, B]` V(s'_t) of the reached state s'_t.
      terminated: `[T, B]` bool, s'_t is terminal (no bootstrap).
      done: `[T, B]` bool, the episode ended at step t (terminated or truncated).
      gamma: discount.
      gae_lambda: GAE's lambda.

    Returns:
      advantages `[T, B]` and value targets `[T, B]` (advantages + values).
    """
    not_terminated = 1.0 - terminated.astype(jnp.float32)
    not_done = 1.0 - done.astype(jnp.float32)
    deltas = rewards + gamma * not_terminated * next_values - values

    def backward(next_advantage, step):
        delta, continues = step
        advantage = delta + gamma * gae_lambda * continues * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(values[0]), (deltas, not_done), reverse=True
    )
    return advantages, advantages + values


@flax.struct.dataclass
class PPOLossTerms:
    """The terms of the PPO loss on one minibatch, all scalars."""

    total: jax.Array
    policy: jax.Array
    value: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array
    clip_fraction: jax.Array


def ppo_loss(
    log_probs: jax.Array,
    old_log_probs: jax.Array,
    advantages: jax.Array,
    values: jax.Array,
    old_values: jax.Array,
    targets: jax.Array,
    entropies: jax.Array,
    clip_eps: float,
    value_coef: float,
    entropy_coef: float,
    clip_value_loss: bool,
) -> PPOLossTerms:
    """Clipped surrogate, (clipped) value loss and entropy bonus on a minibatch `[M]`.

    Args:
      log_probs: `[M]` log pi(a|s) under the current parameters.
      old_log_probs: `[M]` log pi(a|s) under the parameters that acted.
      advantages: `[M]` advantages (already normalized if desired).
      values: `[M]` current value estimates.
      old_values: `[M]` value estimates at acting time.
      targets: `[M]` value targets.
      entropies: `[M]` policy entropies.
      clip_eps: PPO's ratio clip, also the value clip.
      value_coef: weight of the value loss.
      entropy_coef: weight of the entropy bonus.
      clip_value_loss: clip the value update around `old_values`, as PPO2 does.
    """
    log_ratio = log_probs - old_log_probs
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(ratio * advantages, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * advantages)
    policy_loss = -surrogate.mean()

    squared_error = (values - targets) ** 2
    if clip_value_loss:
        clipped_values = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
        squared_error = jnp.maximum(squared_error, (clipped_values - targets) ** 2)
    value_loss = 0.5 * squared_error.mean()

    entropy = entropies.mean()
    total = policy_loss + value_coef * value_loss - entropy_coef * entropy
    return PPOLossTerms(
        total=total,
        policy=policy_loss,
        value=value_loss,
        entropy=entropy,
        # The low-variance estimator of KL(old || new) (Schulman's k3).
        approx_kl=((ratio - 1) - log_ratio).mean(),
        clip_fraction=(jnp.abs(ratio - 1) > clip_eps).mean(),
    )
