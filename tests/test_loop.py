"""`make_train`: short runs of PPO and CNAP, seeds under vmap, the scan bodies alone, bootstrapping, sampler lanes, learning."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.agents.samplers import SAMPLERS
from cnap_jax.config import MUJOCO_ENVS, ConfigError, preset
from cnap_jax.training.loop import (
    bootstrap_values,
    jit_train_seeds,
    make_batch,
    make_optimizer,
    make_train,
    rollout_step,
    train_iteration,
)
from tiny_runs import cnap_config, tiny_config, train_two_seeds


def assert_finite_tree(tree):
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.isfinite(np.asarray(leaf)).all()


def check_short_train(trainer, trained):
    state, metrics = trained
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


def test_short_train_mountaincar(tiny_mountaincar_run):
    check_short_train(*tiny_mountaincar_run)


@pytest.mark.slow  # A learning run on MJX: minutes of compiling on a 2-core CPU. test_mujoco_envs.py steps swimmer by default.
def test_short_train_swimmer():
    check_short_train(*train_two_seeds(tiny_config("swimmer")))


@pytest.mark.slow
@pytest.mark.parametrize("env", [name for name in MUJOCO_ENVS if name != "swimmer"])
def test_short_train_mujoco(env):
    check_short_train(*train_two_seeds(tiny_config(env)))


def test_vmapped_seeds_differ_and_repeat(tiny_mountaincar_run):
    trainer, (state, _) = tiny_mountaincar_run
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
    step = functools.partial(rollout_step, agent=trainer.agent, env=trainer.env, config=trainer.config)
    apply = jax.vmap(jax.vmap(trainer.agent.apply, in_axes=(None, 0, 0)), in_axes=(None, 0, 0))

    @jax.jit  # One program: op by op, CNAP's steps take seconds to dispatch.
    def rollout_and_values(key):
        state = trainer.init(key)
        after, transitions = jax.lax.scan(step, state, None, 13)
        next_values = bootstrap_values(
            after, transitions, jax.random.PRNGKey(2), agent=trainer.agent, env=trainer.env, config=trainer.config
        )
        keys = jax.random.split(jax.random.PRNGKey(3), 13 * 4).reshape(13, 4, -1)
        return transitions, next_values, apply(state.params, transitions.next_obs, keys).value

    transitions, next_values, direct = rollout_and_values(jax.random.PRNGKey(1))
    truncated = np.asarray(transitions.done & ~transitions.terminated)
    assert (truncated.sum(axis=0) == 2).all() and not truncated[-1].any()
    reached = ~np.asarray(transitions.terminated)
    np.testing.assert_allclose(np.asarray(next_values)[reached], np.asarray(direct)[reached], rtol=1e-5, atol=1e-6)


def test_unknown_env_fails_before_compiling():
    with pytest.raises(Exception, match="env must be one of"):
        make_train(dataclasses.replace(tiny_config(), env="cartpole"))


@pytest.mark.slow  # A learning run: the paper's 100 MountainCar episodes for two seeds.
def test_baseline_learns_to_save_action_cost_on_mountaincar():
    """The paper's budget is enough to learn MountainCar's local optimum: random bins cost
    about -40 per episode, a policy that learned to push softly costs a few points."""
    trainer = make_train(preset("mountaincar", "paper"))
    _, metrics = jax.jit(jax.vmap(trainer.train))(jax.random.split(jax.random.PRNGKey(0), 2))
    returns = np.asarray(metrics["train/episode_return"])
    first, last = returns[:, 0], returns[:, -1]
    assert (first < -25).all(), first
    assert (last > -8).all(), last


def test_ppo_ratio_is_one_at_first_minibatch_and_executor_is_frozen():
    trainer = make_train(cnap_config("learned_sampling", gnn_steps=2))
    params_shape = jax.eval_shape(functools.partial(trainer.agent.init, observation_size=2), jax.random.PRNGKey(0))
    assert "processor" not in params_shape["params"]
    frozen_before = jax.tree.map(np.array, trainer.agent.processor_params)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(3))  # Compiled: op by op, a CNAP state takes ~10 s to build.
    iteration = jax.jit(
        functools.partial(
            train_iteration, agent=trainer.agent, env=trainer.env, optimizer=trainer.optimizer, config=trainer.config
        )
    )
    new_state, metrics = iteration(state, None)
    # The stored per-transition keys replay the very trees that acted.
    assert float(metrics["loss/first_ratio_max_deviation"]) < 1e-5
    assert float(metrics["loss/first_ratio_mean"]) == pytest.approx(1.0, abs=1e-6)
    for before, after in zip(jax.tree.leaves(frozen_before), jax.tree.leaves(trainer.agent.processor_params)):
        np.testing.assert_array_equal(before, after)
    changed = jax.tree.map(lambda a, b: not np.allclose(a, b), state.params, new_state.params)
    assert all(jax.tree.leaves(changed["params"]["transition"]))
    for name in ("loss/transition_pos", "loss/transition_neg", "train/sampler_distinct_fraction"):
        assert np.isfinite(metrics[name]), name


def test_the_flat_optimizer_keeps_one_vector_and_steps_as_the_per_leaf_one():
    config = tiny_config()
    flat_config = dataclasses.replace(config, ppo=dataclasses.replace(config.ppo, flat_optimizer=True))
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    params = {"dense": {"kernel": jax.random.normal(keys[0], (5, 3)), "bias": jnp.zeros(3)}, "scale": jnp.ones(())}
    per_leaf, flat = make_optimizer(config), make_optimizer(flat_config)
    states = {"per_leaf": (params, per_leaf.init(params)), "flat": (params, flat.init(params))}
    # One flat Adam moment of all 19 parameters, where the per-leaf optimizer keeps one per leaf.
    assert {leaf.shape for leaf in jax.tree.leaves(states["flat"][1]) if leaf.ndim} == {(19,)}
    for key in keys[1:]:
        # Gradients well above ppo.max_grad_norm (0.5), so the clip acts on every step.
        param_leaves = jax.tree.leaves(params)
        leaf_keys = jax.random.split(key, len(param_leaves))
        grads = jax.tree.unflatten(
            jax.tree.structure(params), [10 * jax.random.normal(k, leaf.shape) for k, leaf in zip(leaf_keys, param_leaves)]
        )
        for name, optimizer in (("per_leaf", per_leaf), ("flat", flat)):
            leaves, opt_state = states[name]
            updates, opt_state = optimizer.update(grads, opt_state, leaves)
            states[name] = (jax.tree.map(jnp.add, leaves, updates), opt_state)
    for a, b in zip(jax.tree.leaves(states["per_leaf"][0]), jax.tree.leaves(states["flat"][0])):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(states["per_leaf"][0]), jax.tree.leaves(params)))


# Each train compiles ~15 s. By default, test_reference_params.py trains expand-all CNAP,
# test_cnap.py planning-none CNAP, and the test above runs an update of learned sampling.
@pytest.mark.slow
@pytest.mark.parametrize("sampler", SAMPLERS)
def test_short_cnap_train_per_sampler(sampler):
    trainer = make_train(cnap_config(sampler))
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert np.isfinite(metrics["loss/total"]).all()
    assert np.isfinite(metrics["loss/transition_pos"]).all()
    for leaf in jax.tree.leaves(state.params):
        assert np.isfinite(leaf).all()


@pytest.mark.slow  # Three CNAP trains; the lanes' seeds, keys and config.json are test_config.py's, by default.
def test_sampler_lanes_train_each_seed_as_its_sampler_alone():
    samplers_in_lanes = ("manual_gaussian", "learned_sampling")
    config = dataclasses.replace(cnap_config(lane_samplers=samplers_in_lanes), num_seeds=2)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    lanes = make_train(config)
    initial = jax.jit(lanes.init_seeds)(keys)
    trained, metrics = jax.jit(lanes.train_seeds)(keys)
    np.testing.assert_array_equal(trained.params["lanes"]["sampler_choice"], [[1.0, 0.0], [0.0, 1.0]])
    # The manual-Gaussian seed never used the learned sampler: its layer got no update.
    np.testing.assert_array_equal(
        trained.params["params"]["sampler_logits"]["kernel"][0], initial.params["params"]["sampler_logits"]["kernel"][0]
    )
    for seed, sampler in enumerate(samplers_in_lanes):
        alone_state, alone_metrics = jax.jit(make_train(cnap_config(sampler)).train)(keys[seed])
        for path, leaf in jax.tree_util.tree_leaves_with_path(alone_state.params):
            lane_leaf = functools.reduce(lambda tree, entry: tree[entry.key], path, trained.params)[seed]
            np.testing.assert_allclose(lane_leaf, leaf, rtol=1e-4, atol=1e-6, err_msg=f"{sampler}: {path}")
        np.testing.assert_allclose(metrics["loss/total"][seed], alone_metrics["loss/total"], rtol=1e-4, atol=1e-6)


def test_a_lanes_trainer_needs_each_seed_s_lane():
    trainer = make_train(dataclasses.replace(cnap_config(lane_samplers=("manual_gaussian", "uniform")), num_seeds=2))
    with pytest.raises(ConfigError, match="init_seeds"):
        jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    with pytest.raises(ConfigError, match="multiple"):
        trainer.lanes(3)


def test_cnap_b_and_cnap_r_lower_to_one_program():
    """`jit_train_seeds` passes the executor's weights as an argument, so rows that differ only in them share a compilation."""
    def lowered(executor: str) -> str:
        config = tiny_config()
        config = dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="cnap", executor=executor))
        program = jit_train_seeds(make_train(config))  # a partial of the jitted function, its first argument the weights
        return program.func.lower(*program.args, jax.random.split(jax.random.PRNGKey(0), 2), None).as_text()

    binary, erdos_renyi = lowered("binary"), lowered("erdos_renyi")
    assert binary == erdos_renyi
