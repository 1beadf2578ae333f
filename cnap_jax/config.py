"""Training configuration: frozen dataclasses, one docstring per field, and the presets.

`cnap_jax.validation.validate` checks every value before anything is compiled; a bad value
stops there with a `ConfigError` of one sentence naming the field.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable

import numpy as np

AGENTS = ("ppo", "cnap")
PRESETS = ("paper", "fast", "authors")
POLICY_HEAD_INITS = ("orthogonal", "pytorch")
PLANNING = ("executor", "zeroed", "none")
TREE_PRECISIONS = ("default", "BF16_BF16_F32", "TF32_TF32_F32", "F32_F32_F32")
"""`agent.tree_precision`'s choices: the platform's default or one of `jax.lax.DotAlgorithmPreset`'s names."""
MUJOCO_ENVS = ("swimmer", "halfcheetah", "humanoid", "humanoidstandup", "ant", "hopper", "walker2d")
ENVS = ("mountaincar",) + MUJOCO_ENVS
"""The shipped environments, whose builders are in `cnap_jax.envs`."""
_ADDED_ENVS: dict[str, str] = {}
"""Envs added in this process by `cnap_jax.envs.register_env`: name -> the shipped env whose presets it takes."""


def env_names() -> tuple[str, ...]:
    """The envs a configuration may name: `ENVS`, then those `cnap_jax.envs.register_env` added in this process."""
    return ENVS + tuple(_ADDED_ENVS)


def add_env_name(name: str, presets_like: str) -> None:
    """Lets configurations name `name`, an env added by `cnap_jax.envs.register_env` (which checks both), with the presets of `presets_like`."""
    _ADDED_ENVS[name] = presets_like


def presets_env(env: str) -> str:
    """The shipped env whose presets `env` takes: itself, or the one it was added like."""
    return _ADDED_ENVS.get(env, env)


def unknown_env_sentence(env: str) -> str:
    """The one sentence for a configuration naming an env that is neither shipped nor added."""
    return (f"env must be one of {', '.join(env_names())}; got {env!r} (an env of your own is added in the process "
            "that trains or reads it, with cnap_jax.envs.register_env).")


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field in one sentence."""


class ScriptRefusal(SystemExit):
    """A script of `experiments/` refuses its settings or files, in one sentence; `run_script` ends with it and exit code 2."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")


def run_script(main: Callable[[], object]) -> None:
    """Runs a script's `main()`; a ScriptRefusal prints its line and exits with 2, as the commands' refusals do."""
    try:
        main()
    except ScriptRefusal as refusal:
        print(refusal, file=sys.stderr)
        raise SystemExit(2) from None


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
    flat_optimizer: bool = False
    """Clip and Adam on one flat vector of all parameters (`optax.flatten`), not leaf by leaf: a shorter minibatch step on a GPU, but it sums the global norm in another order, so it rounds differently."""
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


def seed_lanes(num_seeds: int, num_lanes: int) -> np.ndarray:
    """`[S]` int32, the lane of each seed: `num_lanes` equal blocks of consecutive seeds."""
    return np.arange(num_seeds, dtype=np.int32) // (num_seeds // num_lanes)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run: environment, agent, PPO, normalization, seeds and evaluation."""

    env: str = "mountaincar"
    """Environment name: one of `env_names()` (the shipped `ENVS`, and any added by cnap_jax.envs.register_env)."""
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


def preset(env: str, name: str = "paper") -> TrainConfig:
    """The named preset for an environment.

    `paper` is the paper's regime: on MountainCarContinuous 20 rollouts of
    5 parallel episodes of 999 steps, 1 epoch, lr 1e-3, value coefficient 1, entropy 0.01,
    10 bins; on MuJoCo 1e6 steps, one env, 2048-step rollouts, 10 epochs x 32 minibatches,
    11 bins. `fast` is massively parallel for a GPU, like Brax's own PPO settings.
    `authors` is `paper` changed wherever the authors' released code differs at the level of
    a config field (`authors_changes`).
    """
    if env not in env_names():
        raise ConfigError(unknown_env_sentence(env))
    if name not in PRESETS:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)}; got {name!r}.")
    if name == "authors":
        return authors_changes(preset(env, "paper"))
    if presets_env(env) == "mountaincar":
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
    if presets_env(config.env) == "mountaincar":
        agent = dataclasses.replace(agent, transition_hidden_size=16, pretrain_minibatch_size=128)
    ppo = dataclasses.replace(config.ppo, learning_rate=1e-3, anneal_learning_rate=False, adam_eps=1e-8, gae_lambda=1.0)
    normalization = dataclasses.replace(config.normalization, observations=False, rewards=False)
    return dataclasses.replace(config, agent=agent, ppo=ppo, normalization=normalization)
