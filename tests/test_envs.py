"""Tests of cnap_jax.envs: references, shapes and dtypes, batching, time limits, auto-resets.

Compiling an MJX env's reset and step takes 25-80 s on a 2-core CPU, so the default suite
compiles only mountaincar (cheap) and swimmer; the brax envs are compiled by the tests marked
slow (pytest tests/test_envs.py -m slow) and are only traced (jax.eval_shape) by default.
"""

import dataclasses
import pathlib
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import cnap_jax
from cnap_jax import envs

# name: (observation size, action dimension)
EXPECTED_SIZES = {
    "mountaincar": (2, 1),
    "swimmer": (8, 2),
    "halfcheetah": (17, 6),
    "humanoid": (244, 17),
    "humanoidstandup": (244, 17),
    "ant": (27, 8),
    "hopper": (11, 3),
    "walker2d": (17, 6),
}
BRAX_ENVS = ("halfcheetah", "humanoid", "humanoidstandup", "ant", "hopper", "walker2d")


def _leaf_types(tree):
    """Tree structure and (shape, dtype, weak_type) of every leaf: what jit's cache is keyed on."""
    return jax.tree.structure(tree), [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(tree)]


def test_registry_lists_every_env():
    assert envs.ENV_NAMES == tuple(EXPECTED_SIZES)


def test_unknown_name_raises_at_once_listing_valid_names():
    start = time.perf_counter()
    with pytest.raises(ValueError) as error:
        envs.make_env("cartpole", num_envs=4)
    assert time.perf_counter() - start < 0.1
    for name in envs.ENV_NAMES:
        assert name in str(error.value)


@pytest.mark.parametrize("num_envs, episode_length", [(0, None), (2, 0)])
def test_bad_sizes_raise(num_envs, episode_length):
    with pytest.raises(ValueError):
        envs.make_env("mountaincar", num_envs, episode_length)


@pytest.mark.parametrize("name", envs.ENV_NAMES)
def test_shapes_dtypes_and_default_limit_by_tracing(name):
    """Traces reset and step (no compilation) and checks the state keeps its types."""
    num_envs = 3
    observation_size, action_dim = EXPECTED_SIZES[name]
    env = envs.make_env(name, num_envs)
    assert (env.name, env.num_envs) == (name, num_envs)
    assert env.episode_length == (999 if name == "mountaincar" else 1000)
    assert env.observation_size == observation_size
    assert env.action_spec.dim == action_dim
    assert env.action_spec.low.dtype == env.action_spec.high.dtype == np.float32
    assert np.all(env.action_spec.low < env.action_spec.high)
    hash(env)  # usable as a static argument

    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    action = jax.ShapeDtypeStruct((num_envs, action_dim), jnp.float32)
    next_state = jax.eval_shape(env.step, state, action)

    for field, (shape, dtype) in {
        "obs": ((num_envs, observation_size), jnp.float32),
        "final_obs": ((num_envs, observation_size), jnp.float32),
        "reward": ((num_envs,), jnp.float32),
        "terminated": ((num_envs,), jnp.bool_),
        "truncated": ((num_envs,), jnp.bool_),
        "episode_step": ((num_envs,), jnp.int32),
        "episode_return": ((num_envs,), jnp.float32),
        "completed_return": ((num_envs,), jnp.float32),
        "completed_length": ((num_envs,), jnp.int32),
        "key": ((num_envs, 2), jnp.uint32),
    }.items():
        leaf = getattr(next_state, field)
        assert (leaf.shape, leaf.dtype) == (shape, dtype), field
    for leaf in jax.tree.leaves(next_state.inner):
        assert leaf.shape[0] == num_envs
        assert leaf.dtype != jnp.float64
    # Same structure, shapes, dtypes and weak types before and after a step: jit compiles
    # step once and feeds its output back in without compiling again.
    assert _leaf_types(next_state) == _leaf_types(state)


def test_register_env_gives_a_name_another_builder(monkeypatch):
    monkeypatch.setitem(envs._BUILDERS, "mountaincar", envs._BUILDERS["mountaincar"])  # Restored after the test.
    envs.register_env("mountaincar", lambda: dataclasses.replace(envs.mountaincar_core(), default_episode_length=5))
    assert envs.make_env("mountaincar", num_envs=2).episode_length == 5
    with pytest.raises(ValueError, match="Unknown environment 'cartpole'; valid names: mountaincar, swimmer"):
        envs.register_env("cartpole", envs.mountaincar_core)


def test_mujoco_warnings_become_python_warnings(tmp_path, monkeypatch):
    """brax's half_cheetah.xml makes MuJoCo warn; nothing may be written to the cwd."""
    monkeypatch.chdir(tmp_path)
    with pytest.warns(RuntimeWarning, match="MuJoCo: .*settotalmass"):
        envs.make_env("halfcheetah", num_envs=1)
    assert list(tmp_path.iterdir()) == []


def _tiny_jitted_env(name: str):
    """Two envs with a 3-step limit, and their jitted reset and step."""
    env = envs.make_env(name, num_envs=2, episode_length=3)
    return env, jax.jit(env.reset), jax.jit(env.step)


def _run_and_check_bookkeeping(env, reset, step) -> None:
    """Steps a jitted env past two tiny time limits, checking each step against a numpy tally.

    Checks finiteness, truncation at the limit (and never together with termination), the
    returns and lengths of completed episodes, fresh random auto-resets, action clipping
    (random actions reach 1.5x past the box) and that jit compiles reset and step once.
    """
    num_envs, episode_length = env.num_envs, env.episode_length
    state = reset(jax.random.PRNGKey(0))
    initial_obs = np.asarray(state.obs)
    assert np.all(np.isfinite(initial_obs))
    assert not np.array_equal(initial_obs[0], initial_obs[1]), "each env needs its own reset"
    assert np.all(np.asarray(state.reward) == 0) and not np.any(state.terminated | state.truncated)

    rng = np.random.default_rng(0)
    low, high = env.action_spec.low, env.action_spec.high
    middle, half_width = (low + high) / 2, (high - low) / 2
    tally_return = np.zeros(num_envs, np.float32)
    tally_length = np.zeros(num_envs, np.int32)
    for _ in range(2 * episode_length + 1):
        action = middle + half_width * rng.uniform(-1.5, 1.5, (num_envs, env.action_spec.dim))
        state = step(state, action.astype(np.float32))
        obs, final_obs = np.asarray(state.obs), np.asarray(state.final_obs)
        reward = np.asarray(state.reward)
        terminated, truncated = np.asarray(state.terminated), np.asarray(state.truncated)
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(final_obs))
        assert np.all(np.isfinite(reward))

        tally_return += reward
        tally_length += 1
        done = terminated | truncated
        assert not np.any(terminated & truncated)
        np.testing.assert_array_equal(truncated, (tally_length == episode_length) & ~terminated)
        np.testing.assert_allclose(state.completed_return, np.where(done, tally_return, 0), atol=1e-5)
        np.testing.assert_array_equal(state.completed_length, np.where(done, tally_length, 0))
        tally_return[done], tally_length[done] = 0, 0
        np.testing.assert_allclose(state.episode_return, tally_return, atol=1e-5)
        np.testing.assert_array_equal(state.episode_step, tally_length)
        np.testing.assert_array_equal(obs[~done], final_obs[~done])
        for i in np.flatnonzero(done):
            assert not np.array_equal(obs[i], final_obs[i])
            assert not np.array_equal(obs[i], initial_obs[i]), "auto-reset must draw a fresh state"
    reset(jax.random.PRNGKey(1))
    assert reset._cache_size() == 1
    assert step._cache_size() == 1


@pytest.fixture(scope="module")
def swimmer():
    """The tiny swimmer env, shared so that this module compiles it (~35 s) only once."""
    return _tiny_jitted_env("swimmer")


def test_mountaincar_jitted_bookkeeping():
    _run_and_check_bookkeeping(*_tiny_jitted_env("mountaincar"))


def test_swimmer_jitted_bookkeeping(swimmer):
    _run_and_check_bookkeeping(*swimmer)


@pytest.mark.slow
@pytest.mark.parametrize("name", BRAX_ENVS)
def test_brax_env_jitted_bookkeeping(name):
    _run_and_check_bookkeeping(*_tiny_jitted_env(name))


def test_finished_envs_restart_from_the_states_drawn_in_advance():
    env = envs.make_env("mountaincar", num_envs=3, episode_length=2)
    step, refresh = jax.jit(env.step), jax.jit(env.refresh_resets)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert not np.array_equal(state.obs, state.next_obs), "the first restart differs from the first start"
    actions = jnp.zeros((3, 1))
    state = step(step(state, actions), actions)
    assert state.truncated.all()
    np.testing.assert_array_equal(state.obs, state.next_obs)
    refreshed = refresh(state)
    np.testing.assert_array_equal(refreshed.obs, state.obs)
    assert not np.array_equal(refreshed.next_obs, state.next_obs)
    assert len(np.unique(np.asarray(refreshed.next_obs[:, 0]))) == 3, "each env draws its own"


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


def _gymnasium_swimmer_xml():
    gymnasium = pytest.importorskip("gymnasium")
    return pathlib.Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "swimmer.xml"


def test_vendored_swimmer_xml_is_gymnasiums():
    vendored = pathlib.Path(cnap_jax.__file__).parent / "assets" / "swimmer.xml"
    origin_comment, model = vendored.read_text().split("\n", 1)
    assert origin_comment.startswith("<!--") and "gymnasium" in origin_comment
    assert model == _gymnasium_swimmer_xml().read_text()


def _swimmer_transitions(swimmer, num_steps: int):
    """Yields (qpos [B, 5], qvel [B, 5], action [B, 2], next state) for the first steps."""
    env, reset, step = swimmer
    rng = np.random.default_rng(0)
    state = reset(jax.random.PRNGKey(1))
    for _ in range(num_steps):
        action = rng.uniform(-1, 1, (env.num_envs, env.action_spec.dim)).astype(np.float32)
        qpos, qvel = np.asarray(state.inner.qpos), np.asarray(state.inner.qvel)
        state = step(state, action)
        yield qpos, qvel, action, state


def test_swimmer_matches_mujoco_on_gymnasiums_model(swimmer):
    """MJX physics vs MuJoCo's C engine, with Swimmer-v5's frame skip, observation and reward."""
    model = mujoco.MjModel.from_xml_path(str(_gymnasium_swimmer_xml()))
    data = mujoco.MjData(model)
    frame_skip = 4
    for qpos, qvel, action, state in _swimmer_transitions(swimmer, num_steps=5):
        for i in range(len(action)):
            data.qpos[:], data.qvel[:] = qpos[i], qvel[i]
            mujoco.mj_forward(model, data)
            x_before = data.qpos[0]
            data.ctrl[:] = action[i]
            mujoco.mj_step(model, data, nstep=frame_skip)
            x_velocity = (data.qpos[0] - x_before) / (model.opt.timestep * frame_skip)
            expected_reward = x_velocity - 1e-4 * np.sum(np.square(action[i]))
            expected_obs = np.concatenate([data.qpos[2:], data.qvel])
            np.testing.assert_allclose(state.final_obs[i], expected_obs, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(state.reward[i], expected_reward, rtol=1e-5, atol=1e-5)
        assert not state.terminated.any()


def test_swimmer_matches_gymnasium_swimmer_v5(swimmer):
    """The same through gymnasium's own Swimmer-v5, where its MuJoCo extras are installed."""
    pytest.importorskip("gymnasium.envs.mujoco.swimmer_v5", reason="needs gymnasium[mujoco]")
    import gymnasium

    reference = gymnasium.make("Swimmer-v5").unwrapped
    reference.reset(seed=0)
    for qpos, qvel, action, state in _swimmer_transitions(swimmer, num_steps=5):
        for i in range(len(action)):
            reference.set_state(qpos[i].astype(np.float64), qvel[i].astype(np.float64))
            expected_obs, expected_reward, terminated, _, _ = reference.step(action[i])
            np.testing.assert_allclose(state.final_obs[i], expected_obs, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(state.reward[i], expected_reward, rtol=1e-5, atol=1e-5)
            assert bool(state.terminated[i]) == terminated
