"""Pre-training of CNAP's encoder and transition model on random-action episodes.

The authors' code does this for MountainCar before PPO starts (1000 random episodes, 5
epochs of the TransE loss); `Trainer.init` runs it, inside the same jitted program, when
`agent.pretrain_episodes > 0`. The observation statistics of the random episodes become the
run's initial normalization statistics, so the pre-trained encoder sees the same inputs
when PPO starts.
"""

from __future__ import annotations

import flax.struct
import jax
import optax

from cnap_jax.agents.cnap import CNAPAgent
from cnap_jax.agents.discretization import bins_to_actions
from cnap_jax.agents.networks import Params
from cnap_jax.config import TrainConfig
from cnap_jax.envs import VectorEnv
from cnap_jax.training.normalization import RunningMeanStd
from cnap_jax.training.records import shuffled_minibatches

PRETRAINED_MODULES = ("encoder", "transition")
"""The CNAP modules that the random-episode pre-training trains."""


@flax.struct.dataclass
class PretrainedTransition:
    """CNAP's encoder and transition after pre-training on random episodes, and those episodes' observation statistics."""

    modules: dict[str, Params]
    obs_stats: RunningMeanStd


def collect_random_transitions(key: jax.Array, env: VectorEnv, num_bins: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One time limit of uniformly random bins in each of the env's B envs.

    Returns:
      obs `[T * B, O]`, bins `[T * B, D]` and the reached observations `[T * B, O]`
      (before auto-reset), raw.
    """
    reset_key, run_key = jax.random.split(key)
    spec = env.action_spec

    def step(state, step_key):
        bins = jax.random.randint(step_key, (env.num_envs, spec.dim), 0, num_bins)
        next_state = env.step(state, bins_to_actions(bins, spec.low, spec.high, num_bins))
        return next_state, (state.obs, bins, next_state.final_obs)

    _, (obs, bins, next_obs) = jax.lax.scan(step, env.reset(reset_key), jax.random.split(run_key, env.episode_length))
    flatten = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    return flatten(obs), flatten(bins), flatten(next_obs)


def pretrain_transition(
    agent: CNAPAgent, params: Params, key: jax.Array, *, env: VectorEnv, config: TrainConfig
) -> tuple[Params, RunningMeanStd]:
    """Trains encoder and transition with the TransE loss (weight 1) on random episodes.

    Args:
      agent: the CNAP agent whose `auxiliary_loss` is minimized.
      params: its freshly initialized parameters.
      key: PRNG key.
      env: `agent.pretrain_episodes` parallel envs, one random episode each.
      config: the run's configuration (epochs, minibatch size, learning rate, clip).

    Returns:
      The pre-trained parameters and the observation statistics of the random episodes.
    """
    # Three keys: the epochs' shuffles and the minibatch steps' chain drawn from one key would give the first
    # minibatch's negatives the second epoch's shuffle key (jax.random.split(k, n)[:2] == split(k, 2)).
    collect_key, shuffle_key, steps_key = jax.random.split(key, 3)
    obs, bins, next_obs = collect_random_transitions(collect_key, env, agent.num_bins)
    obs_stats = RunningMeanStd.create((obs.shape[-1],)).update(obs)
    if config.normalization.observations:
        clip = config.normalization.clip
        obs, next_obs = obs_stats.normalize(obs, clip), obs_stats.normalize(next_obs, clip)

    minibatch_size = min(config.agent.pretrain_minibatch_size, obs.shape[0])
    num_minibatches = obs.shape[0] // minibatch_size
    optimizer = optax.adam(config.ppo.learning_rate)

    def loss(params, minibatch, loss_key):
        # The TransE terms at weight 1, whatever weight they get beside PPO later.
        _, terms = agent.auxiliary_loss(params, *minibatch, loss_key)
        return terms["loss/transition_pos"] + terms["loss/transition_neg"]

    def minibatch_step(carry, minibatch):
        params, opt_state, step_key = carry
        step_key, loss_key = jax.random.split(step_key)
        grads = jax.grad(loss)(params, minibatch, loss_key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state, step_key), None

    def epoch(carry, epoch_key):
        minibatches = shuffled_minibatches(epoch_key, (obs, bins, next_obs), num_minibatches, minibatch_size)
        return jax.lax.scan(minibatch_step, carry, minibatches)

    epoch_keys = jax.random.split(shuffle_key, config.agent.pretrain_epochs)
    (params, _, _), _ = jax.lax.scan(epoch, (params, optimizer.init(params), steps_key), epoch_keys)
    return params, obs_stats
