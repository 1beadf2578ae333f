"""The jitted PPO loop: `make_train(config) -> Trainer`, whose `train(key)` is one program.

Each scan body is a top-level function so that a test can call it alone:

* `rollout_step`: one environment step of all envs, `jax.lax.scan`-ned over the unroll.
* `minibatch_step`: one gradient step on a minibatch.
* `ppo_epoch`: the rollout's batch shuffled into minibatches, one `minibatch_step` on each.
* `train_iteration`: one rollout, GAE, then `ppo_epoch` for each epoch.

`Trainer.train(key)` scans `train_iteration`; `trainer.train_seeds(keys)` trains several
seeds in one compiled program (`vmap_seeds`), each in its sampler lane when the config
trains several samplers side by side.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from cnap_jax.agents import acting, distributions
from cnap_jax.agents.cnap import CNAPAgent
from cnap_jax.agents.factory import make_agent
from cnap_jax.agents.networks import Agent, Params
from cnap_jax.config import ConfigError, TrainConfig, seed_lanes
from cnap_jax.envs import VectorEnv, make_env
from cnap_jax.training.losses import compute_gae, ppo_loss
from cnap_jax.training.normalization import RewardScaler, RunningMeanStd, normalize_observations
from cnap_jax.training.records import Batch, Metrics, OptimizationState, RolloutStep, TrainState, shuffled_minibatches
from cnap_jax.training.seeds import vmap_seeds
from cnap_jax.training.transition_warmup import PRETRAINED_MODULES, PretrainedTransition, pretrain_transition
from cnap_jax.validation import validate


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam with global-norm clipping and, optionally, a linear decay to zero, on one flat vector if asked."""
    ppo = config.ppo
    learning_rate: Any = ppo.learning_rate
    if ppo.anneal_learning_rate:
        gradient_steps = ppo.num_updates * ppo.num_epochs * ppo.num_minibatches
        learning_rate = optax.linear_schedule(ppo.learning_rate, 0.0, gradient_steps)
    optimizer = optax.chain(
        optax.clip_by_global_norm(ppo.max_grad_norm),
        optax.adam(learning_rate, eps=ppo.adam_eps),
    )
    return optax.flatten(optimizer) if ppo.flat_optimizer else optimizer


def rollout_step(
    state: TrainState, _: Any, *, agent: Agent, env: VectorEnv, config: TrainConfig
) -> tuple[TrainState, RolloutStep]:
    """Acts in every env once and records the transition."""
    key, act_key, sample_key = jax.random.split(state.key, 3)
    obs = normalize_observations(state.obs_stats, state.env_state.obs, config.normalization)
    acted = acting.act(agent, state.params, obs, act_key, sample_key, action_spec=env.action_spec)

    env_state = env.step(state.env_state, acted.actions)
    done = env_state.terminated | env_state.truncated
    obs_stats = state.obs_stats.update(env_state.obs) if config.normalization.observations else state.obs_stats
    reward = env_state.reward
    reward_scaler = state.reward_scaler
    if config.normalization.rewards:
        reward_scaler, reward = reward_scaler.update_and_scale(
            reward, done, config.ppo.gamma, config.normalization.clip
        )
    next_obs = normalize_observations(obs_stats, env_state.final_obs, config.normalization)

    transition = RolloutStep(
        obs=obs,
        agent_key=acted.agent_keys,
        bins=acted.bins,
        log_prob=acted.log_prob,
        value=acted.output.value,
        next_obs=next_obs,
        reward=reward,
        terminated=env_state.terminated,
        done=done,
        completed_return=env_state.completed_return,
        completed_length=env_state.completed_length,
        agent_aux=acted.output.aux,
    )
    new_state = state.replace(obs_stats=obs_stats, reward_scaler=reward_scaler, env_state=env_state, key=key)
    return new_state, transition


def loss_fn(
    params: Params, batch: Batch, key: jax.Array, *, agent: Agent, config: TrainConfig
) -> tuple[jax.Array, Metrics]:
    """PPO loss plus the agent's auxiliary loss on a minibatch `[M]`."""
    ppo = config.ppo
    output = acting.batched_apply(agent, params, batch.obs, batch.agent_key)
    log_probs = jax.vmap(distributions.log_prob)(output.logits, batch.bins)
    entropies = jax.vmap(distributions.entropy)(output.logits)
    advantages = batch.advantage
    if ppo.normalize_advantages:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    terms = ppo_loss(
        log_probs=log_probs,
        old_log_probs=batch.log_prob,
        advantages=advantages,
        values=output.value,
        old_values=batch.value,
        targets=batch.target,
        entropies=entropies,
        clip_eps=ppo.clip_eps,
        value_coef=ppo.value_coef,
        entropy_coef=ppo.entropy_coef,
        clip_value_loss=ppo.clip_value_loss,
    )
    auxiliary, auxiliary_metrics = agent.auxiliary_loss(params, batch.obs, batch.bins, batch.next_obs, key)
    total = terms.total + auxiliary
    metrics = {
        "loss/total": total,
        "loss/policy": terms.policy,
        "loss/value": terms.value,
        "loss/entropy": terms.entropy,
        "loss/approx_kl": terms.approx_kl,
        "loss/clip_fraction": terms.clip_fraction,
        "loss/ratio_mean": jnp.exp(log_probs - batch.log_prob).mean(),
        "loss/ratio_max_deviation": jnp.abs(jnp.exp(log_probs - batch.log_prob) - 1).max(),
        **auxiliary_metrics,
    }
    return total, metrics


def minibatch_step(
    state: OptimizationState,
    minibatch: Batch,
    *,
    agent: Agent,
    optimizer: optax.GradientTransformation,
    config: TrainConfig,
) -> tuple[OptimizationState, Metrics]:
    """One gradient step on one minibatch."""
    key, loss_key = jax.random.split(state.key)
    grad_fn = jax.grad(functools.partial(loss_fn, agent=agent, config=config), has_aux=True)
    grads, metrics = grad_fn(state.params, minibatch, loss_key)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics["loss/grad_norm"] = optax.tree.norm(grads)
    return OptimizationState(params=params, opt_state=opt_state, key=key), metrics


def ppo_epoch(
    state: OptimizationState,
    _: Any,
    *,
    batch: Batch,
    agent: Agent,
    optimizer: optax.GradientTransformation,
    config: TrainConfig,
) -> tuple[OptimizationState, Metrics]:
    """One epoch: `batch` `[batch_size, ...]` shuffled into minibatches, a `minibatch_step` on each; metrics `[num_minibatches]`."""
    ppo = config.ppo
    key, permutation_key = jax.random.split(state.key)
    minibatches = shuffled_minibatches(permutation_key, batch, ppo.num_minibatches, ppo.minibatch_size)
    step = functools.partial(minibatch_step, agent=agent, optimizer=optimizer, config=config)
    return jax.lax.scan(step, state.replace(key=key), minibatches)


def bootstrap_values(
    state: TrainState, transitions: RolloutStep, key: jax.Array, *, agent: Agent, env: VectorEnv, config: TrainConfig
) -> jax.Array:
    """V(s'_t) `[T, B]` of the states the rollout reached, for GAE; `state` is the state after it.

    Where an episode goes on, s'_t is the next step's observation, whose value the rollout
    already computed (for CNAP with that step's tree sample); after the last step it is the
    envs' current observation. Only the final observations of truncated episodes need a pass
    of their own. An env truncates at most once per `episode_length` steps, so at most
    `B * ceil(T / episode_length)` of them are gathered into one fixed-size batch, evaluated
    together with the current observations: B (1 + ceil(T / episode_length)) network calls
    per rollout instead of T * B.
    """
    unroll_length, num_envs = transitions.done.shape
    capacity = num_envs * -(-unroll_length // env.episode_length)
    truncated = (transitions.done & ~transitions.terminated).reshape(-1)
    (truncated_index,) = jnp.nonzero(truncated, size=capacity, fill_value=truncated.shape[0])
    truncated_obs = jnp.take(transitions.next_obs.reshape((truncated.shape[0], -1)), truncated_index, axis=0, mode="clip")
    current_obs = normalize_observations(state.obs_stats, state.env_state.obs, config.normalization)
    obs = jnp.concatenate([current_obs, truncated_obs])
    values = acting.batched_apply(agent, state.params, obs, jax.random.split(key, obs.shape[0])).value
    following = jnp.concatenate([transitions.value[1:], values[None, :num_envs]]).reshape(-1)
    # Padding indices are out of bounds and dropped.
    return following.at[truncated_index].set(values[num_envs:], mode="drop").reshape(unroll_length, num_envs)


def make_batch(transitions: RolloutStep, next_values: jax.Array, config: TrainConfig) -> Batch:
    """GAE over a `[T, B]` rollout with `next_values` `[T, B]` V(s'_t), flattened to `[T * B]` samples."""
    advantages, targets = compute_gae(
        rewards=transitions.reward,
        values=transitions.value,
        next_values=next_values,
        terminated=transitions.terminated,
        done=transitions.done,
        gamma=config.ppo.gamma,
        gae_lambda=config.ppo.gae_lambda,
    )
    batch = Batch(
        obs=transitions.obs,
        agent_key=transitions.agent_key,
        bins=transitions.bins,
        log_prob=transitions.log_prob,
        value=transitions.value,
        next_obs=transitions.next_obs,
        advantage=advantages,
        target=targets,
    )
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)


def episode_metrics(transitions: RolloutStep) -> Metrics:
    """Mean return and length of the episodes that ended during a rollout (NaN if none)."""
    count = transitions.done.sum()
    mean = lambda x: jnp.where(count > 0, x.sum() / jnp.maximum(count, 1), jnp.nan)  # noqa: E731
    metrics = {
        "train/episode_return": mean(transitions.completed_return),
        "train/episode_length": mean(transitions.completed_length.astype(jnp.float32)),
        "train/episodes": count.astype(jnp.float32),
    }
    metrics.update({f"train/{name}": value.mean() for name, value in transitions.agent_aux.items()})
    return metrics


def train_iteration(
    state: TrainState,
    _: Any,
    *,
    agent: Agent,
    env: VectorEnv,
    optimizer: optax.GradientTransformation,
    config: TrainConfig,
) -> tuple[TrainState, Metrics]:
    """One PPO iteration: a rollout of `unroll_length` steps, then epochs x minibatches."""
    ppo = config.ppo
    # Envs that finish during this rollout restart from initial states drawn for it.
    state = state.replace(env_state=env.refresh_resets(state.env_state))
    state, transitions = jax.lax.scan(
        functools.partial(rollout_step, agent=agent, env=env, config=config), state, None, ppo.unroll_length
    )
    key, bootstrap_key = jax.random.split(state.key)
    state = state.replace(key=key)
    next_values = bootstrap_values(state, transitions, bootstrap_key, agent=agent, env=env, config=config)
    batch = make_batch(transitions, next_values, config)

    key, optimization_key = jax.random.split(state.key)
    optimization = OptimizationState(params=state.params, opt_state=state.opt_state, key=optimization_key)
    epoch = functools.partial(ppo_epoch, batch=batch, agent=agent, optimizer=optimizer, config=config)
    optimization, loss_metrics = jax.lax.scan(epoch, optimization, None, ppo.num_epochs)

    update = state.update + 1
    metrics = {name: value.mean() for name, value in loss_metrics.items()}
    # The first minibatch of the first epoch sees the parameters that acted.
    metrics["loss/first_ratio_mean"] = loss_metrics["loss/ratio_mean"][0, 0]
    metrics["loss/first_ratio_max_deviation"] = loss_metrics["loss/ratio_max_deviation"][0, 0]
    metrics.update(episode_metrics(transitions))
    metrics["train/env_steps"] = (update * ppo.batch_size).astype(jnp.float32)
    new_state = state.replace(params=optimization.params, opt_state=optimization.opt_state, key=key, update=update)
    return new_state, metrics


class InitKeys(NamedTuple):
    """The keys a seed's train state starts from, split from its key by `init_keys`."""

    params: jax.Array
    """The agent's parameters."""
    env: jax.Array
    """The envs' first reset."""
    run: jax.Array
    """`TrainState.key`, which the updates split."""
    pretrain: jax.Array
    """CNAP's transition pre-training."""


def init_keys(key: jax.Array) -> InitKeys:
    """`split(key, 4)` by name: `Trainer.init` and `Trainer.pretrained` both draw from it, so that the latter pre-trains what the former would."""
    return InitKeys(*jax.random.split(key, 4))


@dataclasses.dataclass(frozen=True)
class Trainer:
    """The pure functions of one configuration's training program (jit or vmap them; nothing is compiled here).

    `init(key)` builds the train state, `run(state, num_updates)` continues it by
    `num_updates` PPO iterations, and `train(key)` is the whole run. All three are pure
    and jittable; vmap them over keys to train several seeds at once.
    """

    config: TrainConfig
    env: VectorEnv
    agent: Agent
    optimizer: optax.GradientTransformation
    pretrain_env: VectorEnv | None = None
    """`agent.pretrain_episodes` envs for CNAP's transition pre-training, if it is on."""

    def lanes(self, num_seeds: int) -> jax.Array:
        """`[S]` int32, the lane of each seed: consecutive equal blocks, one per `config.agent.samplers`."""
        num_lanes = len(self.config.agent.samplers)
        if num_seeds % num_lanes:
            raise ConfigError(f"{num_seeds} seeds do not split into the {num_lanes} lane samplers; give a multiple.")
        return jnp.asarray(seed_lanes(num_seeds, num_lanes))

    def init_seeds(self, keys: jax.Array, pretrained: PretrainedTransition | None = None) -> TrainState:
        """`init` of every seed `keys [S, 2]`, each in its lane (see `lanes`); `pretrained` leaves `[S, ...]`."""
        return vmap_seeds(self.init)(keys, pretrained, self.lanes(keys.shape[0]))

    def pretrained(self, key: jax.Array) -> PretrainedTransition:
        """What `init(key)` pre-trains on random episodes (needs `agent.pretrain_episodes > 0`).

        It depends only on the env, the bins, the encoder's and transition's sizes and the
        pre-training settings, so one result serves every variant that shares those (other
        executors, samplers or GNN steps): `init(key, other.pretrained(key))` equals `init(key)`.
        """
        if self.pretrain_env is None:
            raise ConfigError("pretrained() needs CNAP with agent.pretrain_episodes > 0.")
        keys = init_keys(key)
        return self._pretrain(self.agent.init(keys.params, self.env.observation_size), keys.pretrain)

    def _pretrain(self, params: Params, pretrain_key: jax.Array) -> PretrainedTransition:
        params, obs_stats = pretrain_transition(self.agent, params, pretrain_key, env=self.pretrain_env, config=self.config)
        return PretrainedTransition(
            modules={name: params["params"][name] for name in PRETRAINED_MODULES}, obs_stats=obs_stats
        )

    def init(
        self, key: jax.Array, pretrained: PretrainedTransition | None = None, lane: jax.Array | int | None = None
    ) -> TrainState:
        """The train state before the first update.

        Args:
          key: the seed's key.
          pretrained: skips the transition pre-training, see `pretrained`.
          lane: which of `config.agent.samplers` the seed trains (`init_seeds` assigns them);
            required when there are several.
        """
        if lane is None:
            if len(self.config.agent.samplers) > 1:
                raise ConfigError("the config trains several samplers as lanes: use init_seeds / train_seeds, or pass the seed's lane.")
            lane = 0
        keys = init_keys(key)
        params = self.agent.init(keys.params, self.env.observation_size, lane)
        env_state = self.env.reset(keys.env)
        obs_stats = RunningMeanStd.create((self.env.observation_size,))
        if self.pretrain_env is not None:
            pretrained = pretrained if pretrained is not None else self._pretrain(params, keys.pretrain)
            params = {**params, "params": {**params["params"], **pretrained.modules}}
            obs_stats = pretrained.obs_stats
        if self.config.normalization.observations:
            obs_stats = obs_stats.update(env_state.obs)
        return TrainState(
            params=params,
            opt_state=self.optimizer.init(params),
            obs_stats=obs_stats,
            reward_scaler=RewardScaler.create(self.env.num_envs),
            env_state=env_state,
            key=keys.run,
            update=jnp.zeros((), jnp.int32),
        )

    def run(self, state: TrainState, num_updates: int) -> tuple[TrainState, Metrics]:
        """Continues `state` by `num_updates` iterations; metrics are stacked `[num_updates]`."""
        iteration = functools.partial(
            train_iteration, agent=self.agent, env=self.env, optimizer=self.optimizer, config=self.config
        )
        return jax.lax.scan(iteration, state, None, num_updates)

    def train(
        self, key: jax.Array, pretrained: PretrainedTransition | None = None, lane: jax.Array | int | None = None
    ) -> tuple[TrainState, Metrics]:
        return self.run(self.init(key, pretrained, lane), self.config.ppo.num_updates)

    def train_seeds(self, keys: jax.Array, pretrained: PretrainedTransition | None = None) -> tuple[TrainState, Metrics]:
        """`train` of every seed `keys [S, 2]` in one program, each in its lane (see `lanes`)."""
        return vmap_seeds(self.train)(keys, pretrained, self.lanes(keys.shape[0]))


def jit_train_seeds(trainer: Trainer) -> Callable[[jax.Array, PretrainedTransition | None], tuple[TrainState, Metrics]]:
    """`jax.jit(trainer.train_seeds)`, with CNAP's frozen executor weights as an argument rather than constants.

    Trainers that differ only in their executor's weights (CNAP-B and CNAP-R) then lower to one
    program, so that with JAX's persistent compilation cache on it compiles once.
    """
    if not isinstance(trainer.agent, CNAPAgent):
        return jax.jit(trainer.train_seeds)

    def train_seeds(processor_params, keys, pretrained):
        agent = dataclasses.replace(trainer.agent, processor_params=processor_params)
        return dataclasses.replace(trainer, agent=agent).train_seeds(keys, pretrained)

    return functools.partial(jax.jit(train_seeds), trainer.agent.processor_params)


def make_train(config: TrainConfig) -> Trainer:
    """Validates `config` and builds its Trainer (nothing is compiled yet)."""
    validate(config)
    env = make_env(config.env, config.ppo.num_envs, config.episode_length)
    agent = make_agent(config, env.action_spec.dim)
    pretrain_env = None
    if config.agent.kind == "cnap" and config.agent.pretrain_episodes > 0:
        pretrain_env = make_env(config.env, config.agent.pretrain_episodes, config.episode_length)
    return Trainer(config=config, env=env, agent=agent, optimizer=make_optimizer(config), pretrain_env=pretrain_env)
