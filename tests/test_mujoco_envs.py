"""The MuJoCo envs: Swimmer against MuJoCo's C engine and gymnasium's Swimmer-v5, every env's bookkeeping, MuJoCo's warnings.

Compiling an MJX env's reset and step takes 25-80 s on a 2-core CPU, so the default suite
compiles only swimmer (once, for this file); the brax envs are compiled by the tests marked
slow (pytest tests/test_mujoco_envs.py -m slow).
"""

import pathlib
import warnings

import jax
import mujoco
import numpy as np
import pytest

import cnap_jax
from cnap_jax import envs
from env_checks import check_sizes_and_types, run_and_check_bookkeeping, tiny_jitted_env

BRAX_ENVS = ("halfcheetah", "humanoid", "humanoidstandup", "ant", "hopper", "walker2d")


def test_mujoco_warnings_become_python_warnings(tmp_path, monkeypatch, env_registry):
    """A MuJoCo warning writes nothing to the cwd; the one brax's half_cheetah.xml gives on every load is not shown."""
    monkeypatch.chdir(tmp_path)
    model = '<mujoco><compiler settotalmass="1"/><worldbody><body><joint/><geom size="0.1"/></body></worldbody></mujoco>'
    envs._CORES.pop("halfcheetah", None)  # Built anew, so that its model is loaded here.
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="MuJoCo: ")
        envs.make_env("halfcheetah", num_envs=1)  # Also installs the handler: cnap_jax.envs loads MuJoCo on first use.
    with pytest.warns(RuntimeWarning, match="MuJoCo: .*settotalmass"):
        mujoco.MjModel.from_xml_string(model)
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def swimmer():
    """The tiny swimmer env, shared so that this module compiles it (~35 s) only once."""
    return tiny_jitted_env("swimmer")


def test_swimmer_jitted_bookkeeping(swimmer):
    run_and_check_bookkeeping(*swimmer)


def test_swimmer_sizes_types_and_default_limit(swimmer):
    env, reset, step = swimmer
    state = reset(jax.random.PRNGKey(0))
    check_sizes_and_types(env, state, step(state, np.zeros((env.num_envs, env.action_spec.dim), np.float32)))
    assert envs.swimmer_core().default_episode_length == 1000


@pytest.mark.slow
@pytest.mark.parametrize("name", BRAX_ENVS)
def test_brax_env_jitted_bookkeeping(name):
    run_and_check_bookkeeping(*tiny_jitted_env(name))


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
