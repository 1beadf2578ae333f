"""The final evaluation: every seed's and mode's first episodes in one program, as each would run alone, stepped no further once all have ended, kept by the compilation cache; episode summaries per sampler of a lanes run."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax import envs
from cnap_jax.config import AgentConfig, TrainConfig
from cnap_jax.envs import make_env
from cnap_jax.progress import compile_time
from cnap_jax.runs.episodes import MODES, act_on_raw_obs, evaluate_seeds, format_summaries


def one_seed_and_mode(agent, params, obs_stats, key, *, env, config, greedy):
    """The returns `[E]` of one seed's first episodes in one mode, stepped alone: the reference for `evaluate_seeds`."""
    reset_key, run_key = jax.random.split(key)
    policy = functools.partial(act_on_raw_obs, agent, params, obs_stats, env=env, config=config, greedy=greedy)

    def step(carry, step_key):
        env_state, finished, returns = carry
        env_state = env.step(env_state, policy(env_state.obs, step_key))
        returns = jnp.where(finished, returns, returns + env_state.reward)
        return (env_state, finished | env_state.terminated | env_state.truncated, returns), None

    initial = (env.reset(reset_key), jnp.zeros(env.num_envs, bool), jnp.zeros(env.num_envs))
    (_, _, returns), _ = jax.lax.scan(step, initial, jax.random.split(run_key, env.episode_length))
    return returns


@pytest.mark.parametrize("seeds, modes", [(2, tuple(MODES)), (1, ("sampled",))], ids=["2-seeds-both-modes", "1-seed-sampled"])
def test_evaluation_returns_each_seed_and_mode_as_if_alone(reference_run, seeds, modes):
    trainer, states = reference_run.trainer, reference_run.states
    params, obs_stats = jax.tree.map(lambda leaf: leaf[:seeds], (states.params, states.obs_stats))
    env = make_env("mountaincar", 3, 40)
    keys = jax.random.split(jax.random.PRNGKey(5), seeds)
    returns = evaluate_seeds(trainer.agent, params, obs_stats, keys, env=env, config=trainer.config, modes=modes)
    assert list(returns) == list(modes)
    for seed in range(seeds):
        seed_params, seed_stats = jax.tree.map(lambda leaf, seed=seed: leaf[seed], (params, obs_stats))
        for mode in modes:
            alone = jax.jit(functools.partial(one_seed_and_mode, trainer.agent, env=env, config=trainer.config, greedy=MODES[mode]))
            np.testing.assert_allclose(returns[mode][seed], alone(seed_params, seed_stats, keys[seed]), rtol=1e-6)
    assert np.all(returns[modes[0]] != 0), "every episode was stepped"


def test_the_evaluation_steps_no_env_once_every_episode_has_ended(reference_run, env_registry):
    trainer, states = reference_run.trainer, reference_run.states
    core = envs.mountaincar_core()

    def steps_taken(ends_at_once: bool) -> int:
        """Calls of the physics' step in a 10-step evaluation whose episodes all end at the first step, or run on."""
        calls = []

        def step(inner, action):
            jax.debug.callback(lambda: calls.append(1))
            inner, obs, reward, terminated = core.step(inner, action)
            return inner, obs, reward, terminated | ends_at_once

        envs.register_env("mountaincar", lambda: dataclasses.replace(core, step=step))
        keys = jax.random.split(jax.random.PRNGKey(7), 2)
        evaluate_seeds(trainer.agent, states.params, states.obs_stats, keys, env=make_env("mountaincar", 2, 10), config=trainer.config)
        return len(calls)

    running_on = steps_taken(ends_at_once=False)
    assert running_on > 0 and running_on % 10 == 0, "the episodes that run on are stepped for the whole time limit"
    assert steps_taken(ends_at_once=True) == running_on // 10, "the episodes that all end are stepped once"


def test_the_evaluation_program_is_read_back_from_the_compilation_cache(reference_run, capsys):
    trainer, states = reference_run.trainer, reference_run.states
    env = make_env("mountaincar", 2, 12)
    keys = jax.random.split(jax.random.PRNGKey(6), 2)
    evaluate = functools.partial(evaluate_seeds, trainer.agent, states.params, states.obs_stats, keys, env=env, config=trainer.config, show_progress=True)
    first = evaluate()
    capsys.readouterr()
    with compile_time() as clock:
        again = evaluate()
    assert clock.cache_hits == 1, "the program of a second process (a resumed run, the evaluate command) need not be compiled"
    assert all(np.array_equal(first[mode], again[mode]) for mode in MODES)
    printed = capsys.readouterr().err
    assert "compiling the evaluation (2 episodes x 2 seed(s) x 2 mode(s))" in printed
    assert "(the evaluation program came from the persistent compilation cache)" in printed


def test_summaries_split_a_lanes_run_by_sampler():
    lanes = TrainConfig(agent=AgentConfig(kind="cnap", lane_samplers=("manual_gaussian", "uniform")), num_seeds=4)
    returns = np.array([[1.0, 1.0], [1.0, 1.0], [3.0, 3.0], [3.0, 3.0]])
    overall, first, second = format_summaries(lanes, "greedy", returns)
    assert overall.startswith("eval/greedy_return: 2.00 +- 1.00 over 2 episodes x 4 seed(s)")
    assert first.startswith("manual_gaussian: eval/greedy_return: 1.00 +- 0.00 over 2 episodes x 2 seed(s)")
    assert second.startswith("uniform: eval/greedy_return: 3.00 +- 0.00 over 2 episodes x 2 seed(s)")
    assert format_summaries(TrainConfig(num_seeds=4), "greedy", returns) == [overall]
