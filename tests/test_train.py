import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.config import MUJOCO_ENVS, AgentConfig, PPOConfig, TrainConfig, preset
from cnap_jax.training.loop import bootstrap_values, jit_train_seeds, make_batch, make_train, rollout_step, train_iteration
from cnap_jax.training.seeds import vmap_seeds


def tiny_config(env: str = "mountaincar", **ppo_changes) -> TrainConfig:
    ppo = PPOConfig(
        total_steps=2 * 4 * 8, num_envs=4, unroll_length=8, num_epochs=2, num_minibatches=2,
        learning_rate=1e-3, entropy_coef=0.01,
    )
    return TrainConfig(
        env=env,
        episode_length=6,
        agent=AgentConfig(num_bins=5, hidden_size=8, embedding_size=8),
        ppo=dataclasses.replace(ppo, **ppo_changes),
    )


@functools.cache
def trained(env: str):
    trainer = make_train(tiny_config(env))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    return trainer, jax.jit(jax.vmap(trainer.train))(keys)


def assert_finite_tree(tree):
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.isfinite(np.asarray(leaf)).all()


def check_short_train(env: str):
    trainer, (state, metrics) = trained(env)
    assert_finite_tree(state.params)
    assert_finite_tree(state.obs_stats)
    num_updates = trainer.config.ppo.num_updates
    assert metrics["loss/total"].shape == (2, num_updates)
    for name in ("loss/policy", "loss/value", "loss/entropy", "loss/grad_norm", "loss/approx_kl"):
        assert np.isfinite(metrics[name]).all(), name
    np.testing.assert_array_equal(metrics["train/env_steps"][0], [32.0, 64.0])
    # Episodes of 6 steps end inside every 8-step rollout.
    assert (metrics["train/episodes"] > 0).all()
    assert np.isfinite(metrics["train/episode_return"]).all()
    assert (metrics["train/episode_length"] <= 6).all()
    np.testing.assert_array_equal(state.update, [num_updates, num_updates])


def test_short_train_mountaincar():
    check_short_train("mountaincar")


def test_short_train_swimmer():
    check_short_train("swimmer")


@pytest.mark.slow
@pytest.mark.parametrize("env", [name for name in MUJOCO_ENVS if name != "swimmer"])
def test_short_train_mujoco(env):
    check_short_train(env)


def test_vmapped_seeds_differ_and_repeat():
    trainer, (state, metrics) = trained("mountaincar")
    first = jax.tree.leaves(jax.tree.map(lambda x: x[0], state.params))
    second = jax.tree.leaves(jax.tree.map(lambda x: x[1], state.params))
    assert any(not np.allclose(a, b) for a, b in zip(first, second))
    # The same key gives the same run, bitwise.
    keys = jnp.stack([jax.random.PRNGKey(0)] * 2)
    again_state, _ = jax.jit(jax.vmap(trainer.train))(keys)
    for leaf in jax.tree.leaves(jax.tree.map(lambda x: x[0] == x[1], again_state.params)):
        assert np.asarray(leaf).all()
    # And vmapped seed 0 equals seed 0 trained alone.
    alone, _ = jax.jit(trainer.train)(jax.random.split(jax.random.PRNGKey(0), 2)[0])
    for a, b in zip(jax.tree.leaves(alone.params), first):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_vmap_seeds_equals_vmap_for_one_and_two_seeds():
    trainer, (state, _) = trained("mountaincar")
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    one, _ = jax.jit(vmap_seeds(trainer.train))(keys[:1])
    assert all(leaf.shape[0] == 1 for leaf in jax.tree.leaves(one))
    for a, b in zip(jax.tree.leaves(one.params), jax.tree.leaves(state.params)):
        np.testing.assert_allclose(a[0], b[0], rtol=1e-5, atol=1e-6)
    two, _ = jax.jit(vmap_seeds(trainer.train))(keys)
    for a, b in zip(jax.tree.leaves(two.params), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(a, b)


def test_scan_bodies_run_alone():
    trainer = make_train(tiny_config())
    state = trainer.init(jax.random.PRNGKey(1))
    step = functools.partial(rollout_step, agent=trainer.agent, env=trainer.env, config=trainer.config)
    next_state, transition = step(state, None)
    assert transition.obs.shape == (4, 2)
    assert transition.bins.shape == (4, 1) and transition.bins.dtype == jnp.int32
    assert ((transition.bins >= 0) & (transition.bins < 5)).all()
    assert transition.next_obs.shape == (4, 2)
    assert not np.array_equal(next_state.key, state.key)

    after, transitions = jax.lax.scan(step, state, None, 8)
    next_values = bootstrap_values(
        after, transitions, jax.random.PRNGKey(2), agent=trainer.agent, env=trainer.env, config=trainer.config
    )
    batch = make_batch(transitions, next_values, trainer.config)
    assert batch.obs.shape == (32, 2) and batch.advantage.shape == (32,)

    iteration = functools.partial(
        train_iteration, agent=trainer.agent, env=trainer.env, optimizer=trainer.optimizer, config=trainer.config
    )
    new_state, metrics = iteration(state, None)
    assert int(new_state.update) == 1
    # The first minibatch of the first epoch is evaluated with the parameters that acted.
    assert float(metrics["loss/first_ratio_mean"]) == pytest.approx(1.0, abs=1e-6)
    changed = jax.tree.map(lambda a, b: not np.allclose(a, b), state.params, new_state.params)
    assert any(jax.tree.leaves(changed))


@pytest.mark.parametrize("kind", ["ppo", "cnap"])
def test_bootstrap_values_are_the_values_of_the_reached_states(kind):
    """The rollout's own values and the one gathered pass equal V(s'_t) computed at every step.

    Episodes of 6 steps truncate twice in a 13-step rollout; expand-all makes CNAP's
    tree, and so its value, independent of the sampling key.
    """
    config = tiny_config()
    if kind == "cnap":
        agent = dataclasses.replace(config.agent, kind="cnap", sampler="expand_all", transition_hidden_size=8)
        config = dataclasses.replace(config, agent=agent)
    trainer = make_train(config)
    state = trainer.init(jax.random.PRNGKey(1))
    step = functools.partial(rollout_step, agent=trainer.agent, env=trainer.env, config=trainer.config)
    after, transitions = jax.lax.scan(step, state, None, 13)
    next_values = bootstrap_values(
        after, transitions, jax.random.PRNGKey(2), agent=trainer.agent, env=trainer.env, config=trainer.config
    )
    keys = jax.random.split(jax.random.PRNGKey(3), 13 * 4).reshape(13, 4, -1)
    apply = jax.vmap(jax.vmap(trainer.agent.apply, in_axes=(None, 0, 0)), in_axes=(None, 0, 0))
    direct = apply(state.params, transitions.next_obs, keys).value
    truncated = np.asarray(transitions.done & ~transitions.terminated)
    assert (truncated.sum(axis=0) == 2).all() and not truncated[-1].any()
    reached = ~np.asarray(transitions.terminated)
    np.testing.assert_allclose(np.asarray(next_values)[reached], np.asarray(direct)[reached], rtol=1e-5, atol=1e-6)


def test_unknown_env_fails_before_compiling():
    with pytest.raises(Exception, match="env must be one of"):
        make_train(dataclasses.replace(tiny_config(), env="cartpole"))


def test_baseline_learns_to_save_action_cost_on_mountaincar():
    """The paper's budget is enough to learn MountainCar's local optimum: random bins cost
    about -40 per episode, a policy that learned to push softly costs a few points."""
    trainer = make_train(preset("mountaincar", "paper"))
    _, metrics = jax.jit(jax.vmap(trainer.train))(jax.random.split(jax.random.PRNGKey(0), 2))
    returns = np.asarray(metrics["train/episode_return"])
    first, last = returns[:, 0], returns[:, -1]
    assert (first < -25).all(), first
    assert (last > -8).all(), last


def test_cnap_b_and_cnap_r_lower_to_one_program():
    """`jit_train_seeds` passes the executor's weights as an argument, so rows that differ only in them share a compilation."""
    def lowered(executor: str) -> str:
        config = tiny_config()
        config = dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="cnap", executor=executor))
        program = jit_train_seeds(make_train(config))  # a partial of the jitted function, its first argument the weights
        return program.func.lower(*program.args, jax.random.split(jax.random.PRNGKey(0), 2), None).as_text()

    binary, erdos_renyi = lowered("binary"), lowered("erdos_renyi")
    assert binary == erdos_renyi
