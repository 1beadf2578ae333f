"""Evaluation of a trained policy: one episode per parallel env, greedy or sampled."""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from cnap_jax.agents import acting
from cnap_jax.agents.networks import Agent, Params
from cnap_jax.config import TrainConfig
from cnap_jax.envs import VectorEnv
from cnap_jax.envs.vector_env import EnvState
from cnap_jax.progress import compile_ahead, phase
from cnap_jax.training.normalization import RunningMeanStd, normalize_observations
from cnap_jax.training.seeds import vmap_seeds


def act_on_raw_obs(
    agent: Agent,
    params: Params,
    obs_stats: RunningMeanStd,
    obs: jax.Array,
    key: jax.Array,
    *,
    env: VectorEnv,
    config: TrainConfig,
    greedy: bool | jax.Array,
) -> jax.Array:
    """Continuous actions `[B, D]` for raw observations `[B, O]` (`acting.act` after normalizing them); `greedy` may be traced."""
    agent_key, sample_key = jax.random.split(key)
    obs = normalize_observations(obs_stats, obs, config.normalization)
    return acting.act(agent, params, obs, agent_key, sample_key, action_spec=env.action_spec, greedy=greedy).actions


@flax.struct.dataclass
class Evaluation:
    """The envs of every seed and mode part way through their first episode, as one batch `[S * M * E]` (seed-major).

    Attributes:
      env_state: E envs per seed and mode, each seed's from its own reset, the same for every mode.
      finished: `[S * M * E]` bool, the env's first episode has ended.
      returns: `[S * M * E]` float32, the undiscounted return of that episode so far.
    """

    env_state: EnvState
    finished: jax.Array
    returns: jax.Array


def start_evaluation(keys: jax.Array, *, env: VectorEnv, num_modes: int) -> tuple[Evaluation, jax.Array]:
    """The evaluation of every seed `keys [S, 2]` and mode before its first step, and the key of each step and seed `[L, S, 2]`."""
    reset_keys, run_keys = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
    env_state = vmap_seeds(env.reset)(reset_keys)  # [S, E, ...]
    num_seeds = keys.shape[0]
    batch = num_seeds * num_modes * env.num_envs
    env_state = jax.tree.map(  # Shapes spelled out: MJX's states have leaves of size 0, which reshape(-1) cannot take.
        lambda leaf: jnp.broadcast_to(leaf[:, None], (num_seeds, num_modes, *leaf.shape[1:])).reshape(batch, *leaf.shape[2:]),
        env_state,
    )
    step_keys = jax.vmap(lambda key: jax.random.split(key, env.episode_length))(run_keys)  # [S, L, 2]
    evaluation = Evaluation(env_state=env_state, finished=jnp.zeros(batch, bool), returns=jnp.zeros(batch, jnp.float32))
    return evaluation, jnp.moveaxis(step_keys, 1, 0)


def evaluation_step(
    agent: Agent,
    params: Params,
    obs_stats: RunningMeanStd,
    evaluation: Evaluation,
    step_keys: jax.Array,
    *,
    env: VectorEnv,
    config: TrainConfig,
    greedy: jax.Array,
) -> Evaluation:
    """Every seed's and mode's envs one step on, with statistics frozen.

    Args:
      params, obs_stats: of every seed `[S, ...]`.
      step_keys: the step's key of each seed `[S, 2]`; every mode uses the same ones.
      greedy: `[M]` bool, each mode's `greedy`.

    The physics runs on the whole batch `[S * M * E]` at once, and only the policy under
    `vmap` over seeds and modes: vmap's batching of MJX's step under two more axes took
    longer to trace than the step itself.
    """
    num_seeds, num_modes = step_keys.shape[0], greedy.shape[0]
    batch, obs_size = evaluation.env_state.obs.shape
    obs = evaluation.env_state.obs.reshape(num_seeds, num_modes, batch // (num_seeds * num_modes), obs_size)

    def seed_actions(seed_params, seed_stats, seed_obs, key):
        def mode_actions(mode_greedy, mode_obs):
            return act_on_raw_obs(agent, seed_params, seed_stats, mode_obs, key, env=env, config=config, greedy=mode_greedy)

        return vmap_seeds(mode_actions)(greedy, seed_obs)

    actions = vmap_seeds(seed_actions)(params, obs_stats, obs, step_keys)
    env_state = env.step(evaluation.env_state, actions.reshape(batch, actions.shape[-1]))
    done = env_state.terminated | env_state.truncated
    returns = jnp.where(evaluation.finished, evaluation.returns, evaluation.returns + env_state.reward)
    return Evaluation(env_state=env_state, finished=evaluation.finished | done, returns=returns)


MODES = {"greedy": True, "sampled": False}
"""Evaluation modes: each dimension's most likely bin, or bins sampled from the policy."""


def evaluate_seeds(
    agent: Agent,
    params: Params,
    obs_stats: RunningMeanStd,
    keys: jax.Array,
    *,
    env: VectorEnv,
    config: TrainConfig,
    modes: tuple[str, ...] = tuple(MODES),
    show_progress: bool = False,
) -> dict[str, np.ndarray]:
    """The undiscounted return of the first episode of each env, for every seed and mode, with statistics frozen.

    One compiled program, without a host callback, so that JAX's persistent compilation
    cache keeps it: its scan runs for the time limit, which bounds every episode's length, and
    steps no env once every episode has ended (an evaluation where all fall early is short).

    Args:
      params, obs_stats: of every seed `[S, ...]`.
      keys: one evaluation key per seed `[S, 2]`; every mode uses the same ones.
      env: E envs, the episodes of each seed and mode.
      modes: names from `MODES`.
      show_progress: show the seconds of compiling and of evaluating while they run.

    Returns:
      mode -> undiscounted returns `[S, E]`.
    """
    greedy = jnp.array([MODES[mode] for mode in modes])

    @jax.jit
    def program(params, obs_stats, keys):
        step = functools.partial(evaluation_step, agent, params, obs_stats, env=env, config=config, greedy=greedy)
        evaluation, step_keys = start_evaluation(keys, env=env, num_modes=len(modes))

        def skip_once_ended(state, key):
            # The rest of the time limit would change no return. On the CPU the scan with the
            # step under this cond also compiled faster than without it (humanoid: 31-34 s against 41-43 s).
            return jax.lax.cond(jnp.all(state.finished), lambda: state, lambda: step(state, key)), None

        evaluation, _ = jax.lax.scan(skip_once_ended, evaluation, step_keys)
        return evaluation.returns.reshape(keys.shape[0], len(modes), env.num_envs)

    if not show_progress:
        return _by_mode(jax.device_get(program(params, obs_stats, keys)), modes)
    label = f"compiling the evaluation ({env.num_envs} episodes x {keys.shape[0]} seed(s) x {len(modes)} mode(s))"
    compiled = compile_ahead(program, (params, obs_stats, keys), label, "evaluation")
    with phase(f"evaluating (up to {env.episode_length} steps)"):
        returns = jax.device_get(compiled(params, obs_stats, keys))
    return _by_mode(returns, modes)


def _by_mode(returns: np.ndarray, modes: tuple[str, ...]) -> dict[str, np.ndarray]:
    return {mode: returns[:, index] for index, mode in enumerate(modes)}


def summarize(returns: np.ndarray) -> dict[str, float]:
    """Mean and std over all episodes `[S, E]`, and the std of the per-seed means."""
    return {
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "std_over_seeds": float(returns.mean(axis=1).std()),
        "episodes": int(returns.size),
    }


def format_summary(mode: str, returns: np.ndarray) -> str:
    """One line: `eval/<mode>_return: mean +- std over E episodes x S seed(s) (...)`."""
    summary = summarize(returns)
    num_seeds, episodes = returns.shape
    return (
        f"eval/{mode}_return: {summary['mean']:.2f} +- {summary['std']:.2f} "
        f"over {episodes} episodes x {num_seeds} seed(s) (std of seed means {summary['std_over_seeds']:.2f})"
    )


def format_summaries(config: TrainConfig, mode: str, returns: np.ndarray) -> list[str]:
    """`format_summary` of all seeds `[S, E]`, then of each sampler's seeds when the run trained several as lanes."""
    lanes = config.seeds_by_sampler().items()
    return [format_summary(mode, returns)] + [f"{name}: {format_summary(mode, returns[seeds])}" for name, seeds in lanes]


def record_episode(
    agent: Agent,
    params: Params,
    obs_stats: RunningMeanStd,
    key: jax.Array,
    *,
    env: VectorEnv,
    config: TrainConfig,
    greedy: bool,
) -> tuple[object, float]:
    """The states of one episode, for rendering.

    Args:
      env: a one-env `VectorEnv`.

    Returns:
      The env-specific inner state (`EnvState.inner`) at every step of the first episode,
      from the reset on, as host arrays `[L, ...]` (the state the episode ended in is
      replaced by the next reset, so the last one shown is the step before), and the
      episode's undiscounted return.
    """
    reset_key, run_key = jax.random.split(key)
    policy = functools.partial(act_on_raw_obs, agent, params, obs_stats, env=env, config=config, greedy=greedy)

    def step(env_state, step_key):
        next_state = env.step(env_state, policy(env_state.obs, step_key))
        return next_state, (next_state.inner, next_state.terminated | next_state.truncated, next_state.completed_return)

    @jax.jit
    def run(reset_key, run_key):
        initial = env.reset(reset_key)
        _, (inners, done, completed) = jax.lax.scan(step, initial, jax.random.split(run_key, env.episode_length))
        first_and_rest = jax.tree.map(lambda first, rest: jnp.concatenate([first[None], rest]), initial.inner, inners)
        return first_and_rest, done[:, 0], completed[:, 0]

    inners, done, completed = jax.device_get(run(reset_key, run_key))
    # The time limit ends every episode within the scan.
    end = int(np.argmax(done))
    states = jax.tree.map(lambda leaf: leaf[: end + 1, 0], inners)
    return states, float(completed[end])
