"""Evaluation of a trained policy: one episode per parallel env, greedy or sampled."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from cnap_jax import distributions
from cnap_jax.config import TrainConfig
from cnap_jax.discretization import bins_to_actions
from cnap_jax.envs import VectorEnv
from cnap_jax.networks import Agent, Params
from cnap_jax.normalization import RunningMeanStd
from cnap_jax.train import normalize_observations


def act(
    agent: Agent,
    params: Params,
    obs_stats: RunningMeanStd,
    obs: jax.Array,
    key: jax.Array,
    *,
    env: VectorEnv,
    config: TrainConfig,
    greedy: bool,
) -> jax.Array:
    """Continuous actions `[B, D]` for raw observations `[B, O]`."""
    agent_key, sample_key = jax.random.split(key)
    obs = normalize_observations(obs_stats, obs, config.normalization)
    batch = obs.shape[0]
    output = jax.vmap(agent.apply, in_axes=(None, 0, 0))(params, obs, jax.random.split(agent_key, batch))
    if greedy:
        bins = jax.vmap(distributions.mode)(output.logits)
    else:
        bins = jax.vmap(distributions.sample)(jax.random.split(sample_key, batch), output.logits)
    return bins_to_actions(bins, env.action_spec.low, env.action_spec.high, config.agent.num_bins)


def evaluate(
    agent: Agent,
    params: Params,
    obs_stats: RunningMeanStd,
    key: jax.Array,
    *,
    env: VectorEnv,
    config: TrainConfig,
    greedy: bool,
) -> jax.Array:
    """Undiscounted returns `[env.num_envs]` of the first episode of each env.

    Statistics are frozen during evaluation. The scan runs for the time limit, which
    bounds every episode's length.
    """
    reset_key, run_key = jax.random.split(key)
    policy = functools.partial(act, agent, params, obs_stats, env=env, config=config, greedy=greedy)

    def step(carry, step_key):
        env_state, finished, returns = carry
        env_state = env.step(env_state, policy(env_state.obs, step_key))
        done = env_state.terminated | env_state.truncated
        returns = jnp.where(finished, returns, returns + env_state.reward)
        return (env_state, finished | done, returns), None

    env_state = env.reset(reset_key)
    initial = (env_state, jnp.zeros(env.num_envs, bool), jnp.zeros(env.num_envs, jnp.float32))
    (_, _, returns), _ = jax.lax.scan(step, initial, jax.random.split(run_key, env.episode_length))
    return returns
