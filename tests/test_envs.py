"""The registry of `cnap_jax.envs`: its names, `make_env`'s refusals, every env's shapes and dtypes, `register_env`, one trace per env.

The envs are only traced here (jax.eval_shape): compiling an MJX env's reset and step takes
25-80 s on a 2-core CPU. test_vector_env.py, test_mountaincar.py and test_mujoco_envs.py step
them (the brax envs only with -m slow).
"""

import dataclasses
import time

import jax
import jax.numpy as jnp
import pytest

from cnap_jax import envs
from cnap_jax.config import ConfigError, TrainConfig, preset
from cnap_jax.runs.rendering import RenderingUnavailable, check_drawable
from cnap_jax.validation import validate
from env_checks import EXPECTED_SIZES, check_sizes_and_types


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


# The brax envs share one wrapper, halfcheetah's checks it by default; swimmer's types are checked
# on its compiled steps in test_mujoco_envs.py. Tracing an MJX env takes 10-25 s on a 2-core CPU.
@pytest.mark.parametrize(
    "name", [name if name in ("mountaincar", "halfcheetah") else pytest.param(name, marks=pytest.mark.slow) for name in envs.ENV_NAMES]
)
def test_shapes_dtypes_and_default_limit_by_tracing(name):
    """Traces reset and step (no compilation) and checks the state keeps its types."""
    env = envs.make_env(name, num_envs=3)
    assert (env.name, env.num_envs) == (name, 3)
    assert env.episode_length == (999 if name == "mountaincar" else 1000)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    action = jax.ShapeDtypeStruct((3, env.action_spec.dim), jnp.float32)
    check_sizes_and_types(env, state, jax.eval_shape(env.step, state, action))


def test_register_env_gives_a_name_another_builder(env_registry):
    envs.register_env("mountaincar", lambda: dataclasses.replace(envs.mountaincar_core(), default_episode_length=5))
    assert envs.make_env("mountaincar", num_envs=2).episode_length == 5
    with pytest.raises(ValueError, match="'mountaincar' is a shipped env, whose presets are its own; drop presets_like."):
        envs.register_env("mountaincar", envs.mountaincar_core, presets_like="humanoid")


def point_core() -> envs.EnvCore:
    """A point on a line that is paid to stay at 0: a pure-JAX env of one's own."""

    def reset(key):
        position = jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)
        return position, position

    def step(position, action):
        position = position + 0.1 * action
        return position, position, -jnp.abs(position[0]), jnp.abs(position[0]) > 2.0

    return envs.EnvCore(reset, step, envs.Box([-1.0], [1.0]), default_episode_length=50)


def test_an_env_of_ones_own_is_added_with_the_presets_of_a_shipped_one(env_registry):
    with pytest.raises(ValueError, match="'point' is a new env: name the shipped env whose presets it takes"):
        envs.register_env("point", point_core)
    with pytest.raises(ConfigError, match=r"got 'point' \(an env of your own is added in the process that trains or reads it"):
        validate(TrainConfig(env="point"))
    with pytest.raises(ValueError, match="an env's name is a word of letters, digits"):
        envs.register_env("my/point", point_core, presets_like="mountaincar")
    envs.register_env("point", point_core, presets_like="humanoid")
    envs.register_env("point", point_core, presets_like="mountaincar")
    envs.register_env("point", point_core)  # Another builder; the presets stay.
    config = preset("point", "fast")
    assert config.env == "point" and config.agent == preset("mountaincar", "fast").agent
    validate(config)
    env = envs.make_env("point", num_envs=3)
    assert env.episode_length == 50
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    state = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((3, 1), jnp.float32))
    assert state.obs.shape == (3, 1)
    with pytest.raises(RenderingUnavailable, match="frames and videos are drawn for the shipped envs .*; 'point' is not one of them"):
        check_drawable("point")


def test_every_env_of_a_name_shares_one_trace_of_its_physics(env_registry):
    traced = []
    core = envs.mountaincar_core()

    def step(inner, action):
        traced.append(action.shape)
        return core.step(inner, action)

    envs.register_env("mountaincar", lambda: dataclasses.replace(core, step=step))
    for num_envs in (2, 5):  # A training env and an evaluation env, say.
        env = envs.make_env("mountaincar", num_envs)
        state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
        jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((num_envs, 1), jnp.float32))
    assert traced == [(1,)], "one trace of the unbatched step serves both batch sizes"
