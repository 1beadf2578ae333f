"""The registry of `cnap_jax.envs`: its names, `make_env`'s refusals, every env's shapes and dtypes, `register_env`.

Every env is only traced here (jax.eval_shape): compiling an MJX env's reset and step takes
25-80 s on a 2-core CPU. test_vector_env.py, test_mountaincar.py and test_mujoco_envs.py step
them (the brax envs only with -m slow).
"""

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
