"""`validate(config)`: the values of a `TrainConfig` checked before anything is compiled.

A bad value stops with a `ConfigError` of one sentence naming the field, instead of a
traceback from inside jax. The checks read the registries they check against: the envs'
(`config.env_names`), the samplers' (`agents.samplers.SAMPLERS`) and the shipped executors'
(`cnap_jax.executors`). The two checks
that need the env's action size or the backend (expand-all's width, a tree precision the CPU
lacks) are made where the agent is built, `agents.factory.make_agent`.
"""

from __future__ import annotations

import math
from pathlib import Path

from cnap_jax.agents.samplers import SAMPLERS
from cnap_jax.config import (
    AGENTS,
    PLANNING,
    POLICY_HEAD_INITS,
    TREE_PRECISIONS,
    AgentConfig,
    ConfigError,
    PPOConfig,
    TrainConfig,
    env_names,
    unknown_env_sentence,
)
from cnap_jax.executors import SHIPPED_EXECUTORS
from cnap_jax.gnn_executor.storage import MANIFEST_FILE

Check = tuple[bool, str]
"""A condition a valid configuration meets, and the sentence that says which field breaks it."""


def validate(config: TrainConfig) -> None:
    """Raises ConfigError naming the first invalid field."""
    checks = [
        (config.env in env_names(), unknown_env_sentence(config.env)),
        *_agent_choice_checks(config.agent, config.num_seeds),
        *_cnap_checks(config.agent),
        *_network_checks(config.agent),
        (
            config.episode_length is None or config.episode_length >= 1,
            f"episode_length must be positive; got {config.episode_length}.",
        ),
        *_ppo_checks(config.ppo),
        (config.normalization.clip > 0, f"normalization.clip must be positive; got {config.normalization.clip}."),
        (config.num_seeds >= 1, f"num_seeds must be positive; got {config.num_seeds}."),
        # PRNGKey keeps a seed's low 32 bits (64-bit jax is off): seeds 0 and 2**32 would train the same keys.
        (-(2**31) <= config.seed < 2**31, f"seed must lie in [-2**31, 2**31), where every seed draws other keys; got {config.seed}."),
        (config.eval_episodes >= 1, f"eval_episodes must be positive; got {config.eval_episodes}."),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)


def _agent_choice_checks(agent: AgentConfig, num_seeds: int) -> list[Check]:
    """The agent, its executor and its samplers are known ones, and the seeds split evenly among the samplers."""
    every_action = [name for name, spec in SAMPLERS.items() if spec.expands_every_action]
    # The layers' names are parameter names of the one network that holds every lane's layers.
    layer_names = [layer for name in agent.samplers if name in SAMPLERS for layer in SAMPLERS[name].layers(1, agent.num_bins)]
    shared_layers = sorted({layer for layer in layer_names if layer_names.count(layer) > 1})
    return [
        (agent.kind in AGENTS, f"agent.kind must be one of {', '.join(AGENTS)}; got {agent.kind!r}."),
        (agent.num_bins >= 2, f"agent.num_bins must be at least 2; got {agent.num_bins}."),
        (
            agent.executor in SHIPPED_EXECUTORS or (Path(agent.executor) / MANIFEST_FILE).is_file(),
            f"agent.executor must be one of {', '.join(SHIPPED_EXECUTORS)} or the directory of a pretrained executor "
            f"(with its {MANIFEST_FILE}); got {agent.executor!r}, "
            + (f"which holds no {MANIFEST_FILE}." if Path(agent.executor).exists() else
               "which does not exist."),
        ),
        (agent.sampler in SAMPLERS, f"agent.sampler must be one of {', '.join(SAMPLERS)}; got {agent.sampler!r}."),
        (
            all(name in SAMPLERS and name not in every_action for name in agent.lane_samplers),
            f"agent.lane_samplers must be samplers other than {', '.join(every_action)} (whose K differs); got {agent.lane_samplers}.",
        ),
        (
            len(set(agent.lane_samplers)) == len(agent.lane_samplers),
            f"agent.lane_samplers must not repeat a sampler; got {agent.lane_samplers}.",
        ),
        (
            not shared_layers,
            f"agent.lane_samplers {agent.lane_samplers} share the layers {', '.join(shared_layers)}; each sampler of "
            "agents.samplers.SAMPLERS that trains in a lane beside another needs layer names of its own.",
        ),
        (
            not agent.lane_samplers or (len(agent.lane_samplers) >= 2 and agent.kind == "cnap"),
            f"agent.lane_samplers needs the cnap agent and at least two samplers; got {agent.lane_samplers}.",
        ),
        (
            num_seeds % len(agent.samplers) == 0,
            f"num_seeds ({num_seeds}) must be a multiple of the {len(agent.samplers)} lane samplers.",
        ),
    ]


def _cnap_checks(agent: AgentConfig) -> list[Check]:
    """CNAP's tree, transition model and pre-training have sizes and coefficients in range."""
    return [
        (agent.num_neighbours >= 1, f"agent.num_neighbours must be positive; got {agent.num_neighbours}."),
        (1 <= agent.gnn_steps <= 3, f"agent.gnn_steps must be 1, 2 or 3; got {agent.gnn_steps}."),
        (
            math.isfinite(agent.transition_coef) and agent.transition_coef >= 0,
            f"agent.transition_coef must be finite and non-negative; got {agent.transition_coef}.",
        ),
        (
            math.isfinite(agent.transition_hinge) and agent.transition_hinge >= 0,
            f"agent.transition_hinge must be finite and non-negative; got {agent.transition_hinge}.",
        ),
        (
            math.isfinite(agent.transition_sigma) and agent.transition_sigma > 0,
            f"agent.transition_sigma must be finite and positive; got {agent.transition_sigma}.",
        ),
        (
            math.isfinite(agent.gumbel_temperature) and agent.gumbel_temperature > 0,
            f"agent.gumbel_temperature must be finite and positive; got {agent.gumbel_temperature}.",
        ),
        (agent.transition_hidden_size >= 1, f"agent.transition_hidden_size must be positive; got {agent.transition_hidden_size}."),
        (agent.expand_all_limit >= 1, f"agent.expand_all_limit must be positive; got {agent.expand_all_limit}."),
        (agent.pretrain_episodes >= 0, f"agent.pretrain_episodes must be non-negative; got {agent.pretrain_episodes}."),
        (agent.pretrain_epochs >= 1, f"agent.pretrain_epochs must be positive; got {agent.pretrain_epochs}."),
        (agent.pretrain_minibatch_size >= 1, f"agent.pretrain_minibatch_size must be positive; got {agent.pretrain_minibatch_size}."),
    ]


def _network_checks(agent: AgentConfig) -> list[Check]:
    """The networks' init, planning ablation and widths are valid."""
    return [
        (
            agent.policy_head_init in POLICY_HEAD_INITS,
            f"agent.policy_head_init must be one of {', '.join(POLICY_HEAD_INITS)}; got {agent.policy_head_init!r}.",
        ),
        (agent.planning in PLANNING, f"agent.planning must be one of {', '.join(PLANNING)}; got {agent.planning!r}."),
        (
            agent.planning == "executor" or agent.kind == "cnap",
            f"agent.planning {agent.planning!r} ablates CNAP's executor and needs agent.kind cnap; got {agent.kind!r}.",
        ),
        (
            agent.tree_precision in TREE_PRECISIONS,
            f"agent.tree_precision must be one of {', '.join(TREE_PRECISIONS)}; got {agent.tree_precision!r}.",
        ),
        (agent.hidden_size >= 1, f"agent.hidden_size must be positive; got {agent.hidden_size}."),
        (agent.embedding_size >= 1, f"agent.embedding_size must be positive; got {agent.embedding_size}."),
    ]


def _ppo_checks(ppo: PPOConfig) -> list[Check]:
    """PPO's sizes divide and cover the rollout, and its coefficients are in range."""
    return [
        (ppo.num_envs >= 1, f"ppo.num_envs must be positive; got {ppo.num_envs}."),
        (ppo.unroll_length >= 1, f"ppo.unroll_length must be positive; got {ppo.unroll_length}."),
        (ppo.num_epochs >= 1, f"ppo.num_epochs must be positive; got {ppo.num_epochs}."),
        (ppo.num_minibatches >= 1, f"ppo.num_minibatches must be positive; got {ppo.num_minibatches}."),
        (
            ppo.num_minibatches >= 1 and ppo.batch_size % ppo.num_minibatches == 0,
            f"ppo.num_minibatches ({ppo.num_minibatches}) must divide the rollout batch "
            f"num_envs * unroll_length = {ppo.batch_size}.",
        ),
        (
            ppo.total_steps >= ppo.batch_size,
            f"ppo.total_steps ({ppo.total_steps}) must cover at least one rollout of {ppo.batch_size} steps.",
        ),
        (
            math.isfinite(ppo.learning_rate) and ppo.learning_rate > 0,
            f"ppo.learning_rate must be positive; got {ppo.learning_rate}.",
        ),
        (ppo.adam_eps > 0, f"ppo.adam_eps must be positive; got {ppo.adam_eps}."),
        (0 <= ppo.gamma <= 1, f"ppo.gamma must lie in [0, 1]; got {ppo.gamma}."),
        (0 <= ppo.gae_lambda <= 1, f"ppo.gae_lambda must lie in [0, 1]; got {ppo.gae_lambda}."),
        (ppo.clip_eps > 0, f"ppo.clip_eps must be positive; got {ppo.clip_eps}."),
        (
            math.isfinite(ppo.value_coef) and ppo.value_coef >= 0,
            f"ppo.value_coef must be finite and non-negative; got {ppo.value_coef}.",
        ),
        (
            math.isfinite(ppo.entropy_coef) and ppo.entropy_coef >= 0,
            f"ppo.entropy_coef must be finite and non-negative; got {ppo.entropy_coef}.",
        ),
        (ppo.max_grad_norm > 0, f"ppo.max_grad_norm must be positive; got {ppo.max_grad_norm}."),
    ]
