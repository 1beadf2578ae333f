"""MountainCar against gymnasium's MountainCarContinuous-v0: step by step, its cost of actions out of range, its 999-step limit."""

import jax
import numpy as np
import pytest

from cnap_jax import envs


def test_mountaincar_charges_gymnasiums_cost_for_actions_out_of_range():
    """gymnasium clips only the force and charges 0.1 a^2 on the raw action; so does the env."""
    gymnasium = pytest.importorskip("gymnasium")
    env = envs.make_env("mountaincar", num_envs=1)
    step = jax.jit(env.step)
    state = env.reset(jax.random.PRNGKey(1))
    reference = gymnasium.make("MountainCarContinuous-v0").unwrapped
    reference.reset(seed=0)
    reference.state = np.asarray(state.obs[0])
    for action in np.random.default_rng(1).uniform(-3, 3, size=(50, 1)).astype(np.float32):
        state = step(state, action[None])
        expected_obs, expected_reward, _, _, _ = reference.step(action)
        np.testing.assert_allclose(state.final_obs[0], expected_obs, rtol=0, atol=1e-5)
        np.testing.assert_allclose(state.reward[0], expected_reward, rtol=1e-6, atol=1e-5)


def test_mountaincar_matches_gymnasium_step_by_step():
    """Same start, same actions: same observations, rewards and terminations as gymnasium.

    The actions push along the velocity (pumping energy in) with random strength, with random
    actions mixed in; from this start they drive the car into the left wall, then to the goal.
    """
    gymnasium = pytest.importorskip("gymnasium")
    env = envs.make_env("mountaincar", num_envs=1)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    key = jax.random.PRNGKey(0)
    state = reset(key)
    np.testing.assert_array_equal(reset(jax.random.key(0)).obs, state.obs)  # typed keys work too
    position, velocity = np.asarray(state.obs[0])
    assert -0.6 <= position <= -0.4 and velocity == 0
    reference = gymnasium.make("MountainCarContinuous-v0").unwrapped  # no TimeLimit
    reference.reset(seed=0)
    reference.state = np.asarray(state.obs[0])

    rng = np.random.default_rng(0)
    actions, rewards, hit_wall = [], [], False
    for _ in range(env.episode_length):
        velocity = float(state.obs[0, 1])
        if rng.random() < 0.2:
            action = rng.uniform(-1, 1)
        else:
            action = np.sign(velocity or 1.0) * rng.uniform(0.7, 1.0)
        action = np.array([action], np.float32)
        actions.append(action)
        state = step(state, action[None])
        expected_obs, expected_reward, expected_terminated, _, _ = reference.step(action)
        np.testing.assert_allclose(state.final_obs[0], expected_obs, rtol=0, atol=1e-5)
        np.testing.assert_allclose(state.reward[0], expected_reward, rtol=1e-6, atol=1e-5)
        assert bool(state.terminated[0]) == expected_terminated
        assert not state.truncated[0]
        rewards.append(expected_reward)
        hit_wall |= bool(expected_obs[0] == np.float32(-1.2))
        if expected_terminated:
            break
    assert hit_wall and expected_terminated

    steps_to_goal = len(actions)
    np.testing.assert_allclose(state.completed_return[0], sum(rewards), rtol=1e-5)
    assert state.completed_length[0] == steps_to_goal
    position, velocity = np.asarray(state.obs[0])
    assert -0.6 <= position <= -0.4 and velocity == 0, "auto-reset after the goal"

    # Reaching the goal on the very last allowed step is a termination, not a truncation.
    env = envs.make_env("mountaincar", num_envs=1, episode_length=steps_to_goal)
    step = jax.jit(env.step)
    state = env.reset(key)
    for action in actions:
        state = step(state, action[None])
    assert state.terminated[0] and not state.truncated[0]


def test_mountaincar_truncates_at_999_steps_and_charges_the_raw_action():
    num_envs, num_steps = 3, 1000
    env = envs.make_env("mountaincar", num_envs)
    actions = jax.random.uniform(
        jax.random.PRNGKey(1), (num_steps, num_envs, 1), minval=-2.0, maxval=2.0
    )

    @jax.jit
    def rollout(key, actions):
        def one_step(state, action):
            state = env.step(state, action)
            return state, state

        return jax.lax.scan(one_step, env.reset(key), actions)[1]

    states = jax.device_get(rollout(jax.random.PRNGKey(0), actions))
    assert not states.terminated.any(), "random actions do not reach the goal"
    limit = env.episode_length
    assert limit == 999
    assert not states.truncated[: limit - 1].any()
    assert states.truncated[limit - 1].all()
    assert not states.truncated[limit:].any()
    np.testing.assert_array_equal(states.completed_length[limit - 1], limit)
    np.testing.assert_allclose(
        states.completed_return[limit - 1], states.reward[:limit].sum(0), rtol=1e-5
    )
    np.testing.assert_array_equal(states.episode_step[limit], 1)
    # As in gymnasium, the agent pays for the action it sent, though only [-1, 1] of it pushes: 0.1 * a^2.
    expected_reward = -0.1 * np.asarray(actions)[..., 0] ** 2
    np.testing.assert_allclose(states.reward, expected_reward, rtol=1e-5, atol=1e-7)
