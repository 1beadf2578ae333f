"""Evaluation of a trained policy: one episode per parallel env, greedy or sampled."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from cnap_jax.agents import acting
from cnap_jax.agents.networks import Agent, Params
from cnap_jax.config import TrainConfig
from cnap_jax.envs import VectorEnv
from cnap_jax.progress import phase
from cnap_jax.training.normalization import RunningMeanStd, normalize_observations
from cnap_jax.training.seeds import vmap_seeds


def act(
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


def evaluate(
    agent: Agent,
    params: Params,
    obs_stats: RunningMeanStd,
    key: jax.Array,
    *,
    env: VectorEnv,
    config: TrainConfig,
    greedy: bool | jax.Array,
    on_step: Callable[[np.ndarray], None] | None = None,
) -> jax.Array:
    """Undiscounted returns `[env.num_envs]` of the first episode of each env.

    Statistics are frozen during evaluation. The scan runs for the time limit, which
    bounds every episode's length. `on_step`, if given, is called on the host with the index
    of each step as it is taken (for a progress bar; it changes no result).
    """
    reset_key, run_key = jax.random.split(key)
    policy = functools.partial(act, agent, params, obs_stats, env=env, config=config, greedy=greedy)

    def step(carry, step_input):
        step_key, index = step_input
        if on_step is not None:
            jax.debug.callback(on_step, index)
        env_state, finished, returns = carry
        env_state = env.step(env_state, policy(env_state.obs, step_key))
        done = env_state.terminated | env_state.truncated
        returns = jnp.where(finished, returns, returns + env_state.reward)
        return (env_state, finished | done, returns), None

    env_state = env.reset(reset_key)
    initial = (env_state, jnp.zeros(env.num_envs, bool), jnp.zeros(env.num_envs, jnp.float32))
    step_inputs = (jax.random.split(run_key, env.episode_length), jnp.arange(env.episode_length))
    (_, _, returns), _ = jax.lax.scan(step, initial, step_inputs)
    return returns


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
    """`evaluate` for every seed and mode in one compiled program.

    Args:
      params, obs_stats: of every seed `[S, ...]`.
      keys: one evaluation key per seed `[S, 2]`; every mode uses the same ones.
      modes: names from `MODES`.
      show_progress: show the compilation's seconds, then a progress bar over the steps.

    Returns:
      mode -> undiscounted returns `[S, E]`.
    """
    greedy = jnp.array([MODES[mode] for mode in modes])

    def advance(index: np.ndarray) -> None:
        # Calls arrive per seed and mode, not always in order: the bar follows the furthest.
        bar.update(max(0, int(np.max(index)) + 1 - bar.n))

    def all_modes(p, stats, key):
        on_step = advance if show_progress else None
        return vmap_seeds(lambda g: evaluate(agent, p, stats, key, env=env, config=config, greedy=g, on_step=on_step))(greedy)

    program = jax.jit(vmap_seeds(all_modes))
    if not show_progress:
        return _by_mode(jax.device_get(program(params, obs_stats, keys)), modes)
    with phase(f"compiling the evaluation ({env.num_envs} episodes x {keys.shape[0]} seed(s) x {len(modes)} mode(s))"):
        compiled = program.lower(params, obs_stats, keys).compile()
    with tqdm.tqdm(total=env.episode_length, unit="step", desc="evaluate") as bar:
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
    policy = functools.partial(act, agent, params, obs_stats, env=env, config=config, greedy=greedy)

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
