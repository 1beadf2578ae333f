"""Training configuration: frozen dataclasses, one docstring per field, and the presets.

`validate` checks every value before anything is compiled, so that a bad value stops
with one sentence naming the field instead of a traceback from inside jax.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cnap_jax.executors import SHIPPED_EXECUTORS

if TYPE_CHECKING:
    from cnap_jax.agents.samplers import SamplerSpec

AGENTS = ("ppo", "cnap")
PRESETS = ("paper", "fast", "authors")
POLICY_HEAD_INITS = ("orthogonal", "pytorch")
PLANNING = ("executor", "zeroed", "none")
TREE_PRECISIONS = ("default", "BF16_BF16_F32", "TF32_TF32_F32", "F32_F32_F32")
"""`agent.tree_precision`'s choices: the platform's default or one of `jax.lax.DotAlgorithmPreset`'s names."""
MUJOCO_ENVS = ("swimmer", "halfcheetah", "humanoid", "humanoidstandup", "ant", "hopper", "walker2d")
ENVS = ("mountaincar",) + MUJOCO_ENVS


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field in one sentence."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters."""

    total_steps: int = 1_000_000
    """Environment steps to train for, summed over parallel envs (rounded down to whole rollouts)."""
    num_envs: int = 1
    """Parallel environments; the rollout batch is num_envs * unroll_length transitions."""
    unroll_length: int = 2048
    """Steps each environment takes per rollout."""
    num_epochs: int = 10
    """Passes over each rollout batch."""
    num_minibatches: int = 32
    """Minibatches per epoch; must divide the rollout batch."""
    learning_rate: float = 3e-4
    """Adam learning rate at the start of training."""
    anneal_learning_rate: bool = True
    """Decay the learning rate linearly to zero over training."""
    adam_eps: float = 1e-5
    """Adam's epsilon."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE's lambda."""
    clip_eps: float = 0.2
    """Clip range of the probability ratio (and of the value update)."""
    clip_value_loss: bool = True
    """Clip the value update around the acting-time value, as PPO2 does."""
    value_coef: float = 0.5
    """Weight of the value loss."""
    entropy_coef: float = 0.0
    """Weight of the entropy bonus."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    normalize_advantages: bool = True
    """Standardize advantages within each minibatch."""

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_updates(self) -> int:
        return self.total_steps // self.batch_size


@dataclasses.dataclass(frozen=True)
class NormalizationConfig:
    """Running normalization of observations and rewards (VecNormalize)."""

    observations: bool = True
    """Standardize observations with running statistics."""
    rewards: bool = True
    """Divide rewards by the running std of the discounted return."""
    clip: float = 10.0
    """Normalized observations and scaled rewards are clipped to [-clip, clip]."""


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """The agent's architecture."""

    kind: str = "ppo"
    """Agent: 'ppo' is the paper's PPO Baseline, 'cnap' adds the planning tree and executor."""
    num_bins: int = 11
    """N, bins per action dimension."""
    hidden_size: int = 64
    """Width of the encoder's hidden layers."""
    embedding_size: int = 64
    """k, size of the state embedding."""
    executor: str = "erdos_renyi"
    """CNAP: pre-trained executor, one of `cnap_jax.executors.SHIPPED_EXECUTORS` ('erdos_renyi' is CNAP-R, 'binary' CNAP-B), or the directory of one."""
    sampler: str = "manual_gaussian"
    """CNAP: neighbour sampler, one of `agents.samplers.SAMPLERS`."""
    lane_samplers: tuple[str, ...] = ()
    """CNAP: if given, these samplers (none that expands every action, as expand_all) train side by side in one program and `sampler` is unused; the seeds are split into equal consecutive blocks, one per sampler, each block with the same keys."""
    num_neighbours: int = 10
    """CNAP: K, actions expanded per tree node (expand_all always expands all N^D)."""
    gnn_steps: int = 1
    """CNAP: d, depth of the tree and number of executor rounds."""
    expand_all_limit: int = 1024
    """CNAP: the largest N^D that expand_all accepts."""
    transition_hidden_size: int = 64
    """CNAP: width of the transition model's hidden layers."""
    transition_coef: float = 1e-3
    """CNAP: weight of the TransE transition loss."""
    transition_hinge: float = 1.0
    """CNAP: hinge of the TransE negative term."""
    transition_sigma: float = 0.5
    """CNAP: TransE energies are squared distances over 2 sigma^2."""
    gumbel_temperature: float = 1.0
    """CNAP: softmax temperature of the Gumbel-softmax samplers."""
    pretrain_episodes: int = 0
    """CNAP: random-action episodes to pre-train encoder and transition on before PPO (0: none)."""
    pretrain_epochs: int = 5
    """CNAP: epochs of that pre-training."""
    pretrain_minibatch_size: int = 1024
    """CNAP: minibatch size of that pre-training."""
    policy_head_init: str = "orthogonal"
    """Init of the policy head: 'orthogonal' (gain 0.01, bias 0) or 'pytorch' (torch.nn.Linear's default: weight and bias U(+-1/sqrt(fan_in)), as the authors' code)."""
    tree_precision: str = "default"
    """CNAP: matmul algorithm of the planning tree and executor (encoder, transition, projections, processor rounds; not the heads or the TransE loss): 'default' (the platform's: float32 on CPU, TF32 on recent NVIDIA GPUs) or a `jax.lax.DotAlgorithmPreset` name, e.g. 'BF16_BF16_F32' (bf16 inputs, f32 accumulation)."""
    planning: str = "executor"
    """CNAP: what the heads read beside z: 'executor' the executed tree (CNAP), 'zeroed' zeros in its place (the planning ablation: heads see [z, 0]), 'none' nothing (no tree: the PPO Baseline with CNAP's pre-trained encoder and TransE loss, the authors' baseline)."""

    @property
    def samplers(self) -> tuple[str, ...]:
        """The samplers trained: `lane_samplers`, or `sampler` alone."""
        return self.lane_samplers or (self.sampler,)

    def tree_width(self, action_dim: int) -> int:
        """K, or N^D for a sampler that expands every action (expand_all); sampler lanes share `num_neighbours`."""
        return sampler_registry()[self.samplers[0]].tree_width(self.num_neighbours, action_dim, self.num_bins)


def sampler_registry() -> dict[str, SamplerSpec]:
    """`agents.samplers.SAMPLERS`, imported when first needed: it imports jax, and `import cnap_jax.config` should not."""
    from cnap_jax.agents.samplers import SAMPLERS

    return SAMPLERS


def seed_lanes(num_seeds: int, num_lanes: int) -> np.ndarray:
    """`[S]` int32, the lane of each seed: `num_lanes` equal blocks of consecutive seeds."""
    return np.arange(num_seeds, dtype=np.int32) // (num_seeds // num_lanes)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run: environment, agent, PPO, normalization, seeds and evaluation."""

    env: str = "mountaincar"
    """Environment name (see cnap_jax.envs.ENV_NAMES)."""
    episode_length: int | None = None
    """Time limit in steps; None uses the environment's own (999 for mountaincar, 1000 for MuJoCo)."""
    agent: AgentConfig = AgentConfig()
    """The agent."""
    ppo: PPOConfig = PPOConfig()
    """PPO hyperparameters."""
    normalization: NormalizationConfig = NormalizationConfig()
    """Observation and reward normalization."""
    seed: int = 0
    """Base seed; training seeds and evaluation seeds are derived from it and never overlap."""
    num_seeds: int = 1
    """Seeds trained at once under jax.vmap."""
    eval_episodes: int = 100
    """Episodes per seed in the final evaluation."""

    def seeds_by_sampler(self) -> dict[str, np.ndarray]:
        """The seed indices of each of `agent.lane_samplers`, in order; {} without sampler lanes."""
        lanes = seed_lanes(self.num_seeds, len(self.agent.lane_samplers) or 1)
        return {name: np.flatnonzero(lanes == lane) for lane, name in enumerate(self.agent.lane_samplers)}


Check = tuple[bool, str]
"""A condition a valid configuration meets, and the sentence that says which field breaks it."""


def validate(config: TrainConfig) -> None:
    """Raises ConfigError naming the first invalid field."""
    checks = [
        (config.env in ENVS, f"env must be one of {', '.join(ENVS)}; got {config.env!r}."),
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
        (config.eval_episodes >= 1, f"eval_episodes must be positive; got {config.eval_episodes}."),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)


def _agent_choice_checks(agent: AgentConfig, num_seeds: int) -> list[Check]:
    """The agent, its executor and its samplers are known ones, and the seeds split evenly among the samplers."""
    samplers = sampler_registry()
    every_action = [name for name, spec in samplers.items() if spec.expands_every_action]
    return [
        (agent.kind in AGENTS, f"agent.kind must be one of {', '.join(AGENTS)}; got {agent.kind!r}."),
        (agent.num_bins >= 2, f"agent.num_bins must be at least 2; got {agent.num_bins}."),
        (
            # manifest.json is cnap_jax.executor.MANIFEST_FILE; importing that module would pull in jax.
            agent.executor in SHIPPED_EXECUTORS or (Path(agent.executor) / "manifest.json").is_file(),
            f"agent.executor must be one of {', '.join(SHIPPED_EXECUTORS)} or the directory of a pretrained executor "
            f"(with its manifest.json); got {agent.executor!r}.",
        ),
        (agent.sampler in samplers, f"agent.sampler must be one of {', '.join(samplers)}; got {agent.sampler!r}."),
        (
            all(name in samplers and name not in every_action for name in agent.lane_samplers),
            f"agent.lane_samplers must be samplers other than {', '.join(every_action)} (whose K differs); got {agent.lane_samplers}.",
        ),
        (
            len(set(agent.lane_samplers)) == len(agent.lane_samplers),
            f"agent.lane_samplers must not repeat a sampler; got {agent.lane_samplers}.",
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
        (agent.transition_sigma > 0, f"agent.transition_sigma must be positive; got {agent.transition_sigma}."),
        (agent.gumbel_temperature > 0, f"agent.gumbel_temperature must be positive; got {agent.gumbel_temperature}."),
        (agent.pretrain_episodes >= 0, f"agent.pretrain_episodes must be non-negative; got {agent.pretrain_episodes}."),
        (agent.pretrain_minibatch_size >= 1, f"agent.pretrain_minibatch_size must be positive; got {agent.pretrain_minibatch_size}."),
    ]


def _network_checks(agent: AgentConfig) -> list[Check]:
    """The networks' init, planning ablation and widths are valid."""
    return [
        # The ablation options of issue 25.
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


def preset(env: str, name: str = "paper") -> TrainConfig:
    """The named preset for an environment.

    `paper` is the paper's regime: on MountainCarContinuous 20 rollouts of
    5 parallel episodes of 999 steps, 1 epoch, lr 1e-3, value coefficient 1, entropy 0.01,
    10 bins; on MuJoCo 1e6 steps, one env, 2048-step rollouts, 10 epochs x 32 minibatches,
    11 bins. `fast` is massively parallel for a GPU, like Brax's own PPO settings.
    `authors` is `paper` changed wherever the authors' released code differs at the level of
    a config field (`authors_changes`).
    """
    if env not in ENVS:
        raise ConfigError(f"env must be one of {', '.join(ENVS)}; got {env!r}.")
    if name not in PRESETS:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)}; got {name!r}.")
    if name == "authors":
        return authors_changes(preset(env, "paper"))
    if env == "mountaincar":
        # CNAP on MountainCar expands all 10 actions and pre-trains its transition model on
        # 1000 random episodes, as the authors' code does.
        agent = AgentConfig(
            num_bins=10, hidden_size=16, embedding_size=50, sampler="expand_all", pretrain_episodes=1000
        )
        if name == "paper":
            # The paper's minibatch of 128 does not divide the 5 x 999 batch; 37 minibatches
            # of 135 is the nearest exact split.
            ppo = PPOConfig(
                total_steps=20 * 5 * 999, num_envs=5, unroll_length=999, num_epochs=1, num_minibatches=37,
                learning_rate=1e-3, value_coef=1.0, entropy_coef=0.01,
            )
        else:
            ppo = PPOConfig(
                total_steps=1_048_576, num_envs=256, unroll_length=64, num_epochs=4, num_minibatches=8,
                learning_rate=1e-3, value_coef=1.0, entropy_coef=0.01,
            )
    else:
        agent = AgentConfig(num_bins=11, hidden_size=64, embedding_size=64)
        if name == "paper":
            ppo = PPOConfig()
        else:
            # Brax's humanoid settings: 2048 envs, 327,680 transitions per update (brax: 16
            # unrolls of 10 steps; here one unroll of 160), 8 epochs x 32 minibatches.
            ppo = PPOConfig(
                total_steps=20 * 327_680, num_envs=2048, unroll_length=160, num_epochs=8, num_minibatches=32,
                gamma=0.97, entropy_coef=1e-3,
            )
    return TrainConfig(env=env, agent=agent, ppo=ppo)


def authors_changes(config: TrainConfig) -> TrainConfig:
    """`config` with the settings of the authors' released code where they are config fields.

    Adam at its default lr of 1e-3 and eps of 1e-8, constant (their --lr flag is ignored, and
    lr decay is off); Monte Carlo returns (GAE off: lambda 1); no observation or reward
    normalization; PyTorch's default init of the policy head; on MountainCar their TransE
    hidden size of 16 and TransE pre-training minibatch of 128. Their other differences are
    not config fields and stay ours: our tanh on the encoder's output (theirs has none), the
    LayerNorm's place in the transition model, our two-layer message function (theirs: one
    layer), our bootstrapping at the time limit (theirs treats it as a terminal state), and
    their executor pre-trained with sum aggregation but run with max (which we take for a bug).
    """
    agent = dataclasses.replace(config.agent, policy_head_init="pytorch")
    if config.env == "mountaincar":
        agent = dataclasses.replace(agent, transition_hidden_size=16, pretrain_minibatch_size=128)
    ppo = dataclasses.replace(config.ppo, learning_rate=1e-3, anneal_learning_rate=False, adam_eps=1e-8, gae_lambda=1.0)
    normalization = dataclasses.replace(config.normalization, observations=False, rewards=False)
    return dataclasses.replace(config, agent=agent, ppo=ppo, normalization=normalization)
