import dataclasses
import functools
import json

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cnap_jax.agents import samplers
from cnap_jax.agents.cnap import CNAPAgent, CNAPNetwork, SharedInputDense, TreeSpec, execute_tree
from cnap_jax.agents.samplers import SAMPLERS
from cnap_jax.config import AgentConfig, ConfigError, PPOConfig, TrainConfig
from cnap_jax.gnn_executor.processor import Processor, init_executor, processor_params_of
from cnap_jax.runs.run_folder import train_keys
from cnap_jax.training.checkpoints import config_from_json, config_to_json
from cnap_jax.training.loop import make_train, train_iteration

PROCESSOR = processor_params_of(init_executor(jax.random.PRNGKey(0), 50))


def make_agent(sampler="manual_gaussian", action_dim=2, num_bins=5, num_neighbours=3, depth=2):
    if sampler == "expand_all":
        num_neighbours = num_bins**action_dim
    tree = TreeSpec(action_dim, num_bins, num_neighbours, depth, (sampler,), gumbel_temperature=1.0, gamma=0.99)
    network = CNAPNetwork(tree=tree, hidden_size=8, embedding_size=6, transition_hidden_size=8, executor_hidden_size=50)
    return CNAPAgent(network, PROCESSOR, transition_coef=1e-3, transition_hinge=1.0, transition_sigma=0.5)


# Every sampler jitted; op-by-op (slow to dispatch) for one parameter-free and one learned sampler.
@pytest.mark.parametrize(
    "sampler, jit",
    [(sampler, True) for sampler in SAMPLERS] + [("manual_gaussian", False), ("learned_sampling", False)],
)
def test_every_sampler_gives_finite_outputs(sampler, jit):
    agent = make_agent(sampler, depth=1 if sampler == "expand_all" else 2)
    params = agent.init(jax.random.PRNGKey(1), 4)
    apply = jax.jit(agent.apply) if jit else agent.apply
    output = apply(params, jnp.linspace(-1, 1, 4), jax.random.PRNGKey(2))
    assert output.logits.shape == (2, 5)
    assert output.value.shape == ()
    assert np.isfinite(output.logits).all() and np.isfinite(output.value)
    for value in output.aux.values():
        assert np.isfinite(value)


@pytest.mark.parametrize("sampler", ["manual_gaussian", "learned_gaussian", "reuse_policy", "learned_sampling", "uniform"])
def test_samplers_give_k_valid_one_hots(sampler):
    inputs = {
        "learned_gaussian": {"mean": jnp.array([1.0, 3.0]), "std": jnp.array([0.5, 2.0])},
        "reuse_policy": {"logits": jnp.zeros((2, 5)), "temperature": 1.0},
        "learned_sampling": {"logits": jnp.zeros((2, 5)), "temperature": 1.0},
    }.get(sampler, {})
    one_hots = samplers.SAMPLERS[sampler].draw(jax.random.PRNGKey(0), inputs, 7, 2, 5)
    assert one_hots.shape == (7, 2, 5)
    np.testing.assert_allclose(one_hots.sum(-1), 1.0, atol=1e-6)
    assert set(np.unique(np.asarray(one_hots))) <= {0.0, 1.0}


def test_manual_gaussian_is_centred_and_clipped():
    one_hots = samplers.manual_gaussian(jax.random.PRNGKey(0), {}, 20000, 1, 11)
    bins = np.asarray(one_hots.argmax(-1))[:, 0]
    assert bins.min() == 0 and bins.max() == 10
    draws = np.clip(np.round(5.5 + 2.75 * np.random.default_rng(0).normal(size=200000)), 0, 10)
    assert abs(bins.mean() - draws.mean()) < 0.05


def test_expand_all_enumerates_every_action_once():
    one_hots = samplers.expand_all(jax.random.PRNGKey(0), {}, 27, 3, 3)
    bins = np.asarray(one_hots.argmax(-1))
    assert bins.shape == (27, 3)
    assert len({tuple(row) for row in bins}) == 27
    with pytest.raises(ValueError, match="27"):
        samplers.expand_all(jax.random.PRNGKey(0), {}, 10, 3, 3)


def test_tree_children_hang_under_their_parents():
    agent = make_agent("uniform", num_neighbours=3, depth=2)
    params = agent.init(jax.random.PRNGKey(1), 4)
    tree = agent.network.apply(params, jnp.ones(4), jax.random.PRNGKey(5), method=CNAPNetwork.grow_tree)
    assert [e.shape for e in tree.node_embeddings] == [(1, 6), (3, 6), (9, 6)]
    assert [a.shape for a in tree.node_actions] == [(3, 2, 5), (9, 2, 5)]
    assert [e.shape for e in tree.edge_latents] == [(1, 3, 50), (3, 3, 50)]
    next_embedding = functools.partial(agent.network.apply, params, method=CNAPNetwork.next_embedding)
    for level in (0, 1):
        parents, children = tree.node_embeddings[level], tree.node_embeddings[level + 1]
        for child in range(children.shape[0]):
            expected = next_embedding(parents[child // 3][None], tree.node_actions[level][child][None, None])
            np.testing.assert_allclose(children[child], expected[0, 0], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("shared_first", [True, False])
def test_shared_input_dense_is_dense_over_the_concatenation(shared_first):
    shared = jax.random.normal(jax.random.PRNGKey(0), (3, 4))
    own = jax.random.normal(jax.random.PRNGKey(1), (3, 5, 6))
    layer = SharedInputDense(7, shared_first=shared_first)
    params = layer.init(jax.random.PRNGKey(2), shared, own)
    broadcast = jnp.broadcast_to(shared[:, None], (3, 5, 4))
    inputs = jnp.concatenate([broadcast, own] if shared_first else [own, broadcast], axis=-1)
    dense = nn.Dense(7)
    dense_params = dense.init(jax.random.PRNGKey(2), inputs)
    # Same initialization as nn.Dense, and the same function of the concatenated inputs.
    chex.assert_trees_all_equal(params, dense_params)
    np.testing.assert_allclose(layer.apply(params, shared, own), dense.apply(params, inputs), rtol=1e-5, atol=1e-6)


def test_dense_tree_execution_matches_segment_max_graph():
    """The dense path on a hand-built 2-level tree equals the padded-graph path."""
    K, H = 2, 50
    rng = np.random.default_rng(0)
    node_latents = [jnp.asarray(rng.normal(size=(K**l, H)), jnp.float32) for l in range(3)]
    edge_latents = [jnp.asarray(rng.normal(size=(K**l, K, H)), jnp.float32) for l in range(2)]
    dense = execute_tree(PROCESSOR, node_latents, edge_latents)

    # Nodes: root 0, level 1: 1..2, level 2: 3..6; node 1 + j of level 1 has children 3 + 2j, 4 + 2j.
    nodes = jnp.concatenate(node_latents)
    senders = jnp.array([1, 2, 3, 4, 5, 6])
    receivers = jnp.array([0, 0, 1, 1, 2, 2])
    edges = jnp.concatenate([edge_latents[0].reshape(-1, H), edge_latents[1].reshape(-1, H)])
    processor = Processor(hidden=H)
    for _ in range(2):
        nodes = processor.apply(PROCESSOR, nodes, edges, senders, receivers, jnp.ones(6, bool))
    np.testing.assert_allclose(dense, nodes[0], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("sampler, names", [("learned_gaussian", ("sampler_mean", "sampler_std")), ("learned_sampling", ("sampler_logits",)), ("reuse_policy", ("heads",))])
def test_learned_samplers_receive_gradients(sampler, names):
    agent = make_agent(sampler, depth=1)
    params = agent.init(jax.random.PRNGKey(1), 4)

    def value(params):
        return agent.apply(params, jnp.linspace(-1, 1, 4), jax.random.PRNGKey(3)).value

    grads = jax.grad(value)(params)["params"]
    for name in names:
        norm = optax.tree.norm(grads[name])
        assert np.isfinite(norm) and norm > 0, name


def toy_transitions(key, count):
    """Known dynamics: the action's bin moves the observation by 0.2 * (bin - 2)."""
    obs_key, bin_key = jax.random.split(key)
    obs = jax.random.normal(obs_key, (count, 4))
    bins = jax.random.randint(bin_key, (count, 2), 0, 5)
    next_obs = obs.at[:, :2].add(0.2 * (bins - 2))
    return obs, bins, next_obs


def test_transition_loss_falls_on_known_dynamics():
    agent = make_agent(depth=1)
    params = agent.init(jax.random.PRNGKey(1), 4)
    optimizer = optax.adam(3e-3)

    def loss(params, key):
        obs, bins, next_obs = toy_transitions(key, 128)
        _, terms = agent.auxiliary_loss(params, obs, bins, next_obs, key)
        return terms["loss/transition_pos"] + terms["loss/transition_neg"]

    @jax.jit
    def step(carry, key):
        params, opt_state = carry
        value, grads = jax.value_and_grad(loss)(params, key)
        updates, opt_state = optimizer.update(grads, opt_state)
        return (optax.apply_updates(params, updates), opt_state), value

    _, losses = jax.lax.scan(step, (params, optimizer.init(params)), jax.random.split(jax.random.PRNGKey(2), 300))
    assert float(losses[-20:].mean()) < 0.3 * float(losses[:20].mean())


def cnap_config(sampler="manual_gaussian", **agent_changes) -> TrainConfig:
    agent = AgentConfig(
        kind="cnap", num_bins=5, hidden_size=8, embedding_size=8, sampler=sampler, num_neighbours=3,
        transition_hidden_size=8,
    )
    return TrainConfig(
        env="mountaincar",
        episode_length=6,
        agent=dataclasses.replace(agent, **agent_changes),
        ppo=PPOConfig(total_steps=2 * 4 * 8, num_envs=4, unroll_length=8, num_epochs=2, num_minibatches=2),
    )


def test_ppo_ratio_is_one_at_first_minibatch_and_executor_is_frozen():
    trainer = make_train(cnap_config("learned_sampling", gnn_steps=2))
    assert "processor" not in trainer.agent.init(jax.random.PRNGKey(0), 2)["params"]
    frozen_before = jax.tree.map(np.array, trainer.agent.processor_params)
    state = trainer.init(jax.random.PRNGKey(3))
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


# Two samplers in the default suite, every sampler with -m slow (each train compiles ~15 s).
@pytest.mark.parametrize(
    "sampler",
    [s if s in ("expand_all", "learned_sampling") else pytest.param(s, marks=pytest.mark.slow) for s in SAMPLERS],
)
def test_short_cnap_train_per_sampler(sampler):
    trainer = make_train(cnap_config(sampler))
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert np.isfinite(metrics["loss/total"]).all()
    assert np.isfinite(metrics["loss/transition_pos"]).all()
    for leaf in jax.tree.leaves(state.params):
        assert np.isfinite(leaf).all()


def test_transition_pretraining_runs_in_init():
    trainer = make_train(cnap_config("expand_all", pretrain_episodes=3, pretrain_epochs=2, pretrain_minibatch_size=4))
    fresh = trainer.agent.init(jax.random.split(jax.random.PRNGKey(0), 4)[0], 2)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    assert not np.allclose(state.params["params"]["transition"]["Dense_0"]["kernel"], fresh["params"]["transition"]["Dense_0"]["kernel"])
    assert np.asarray(state.obs_stats.count) > 3 * 6


def test_pretraining_serves_variants_with_other_executor_sampler_and_depth():
    pretraining = dict(pretrain_episodes=3, pretrain_epochs=2, pretrain_minibatch_size=4)
    mine = make_train(cnap_config("expand_all", executor="binary", gnn_steps=2, **pretraining))
    other = make_train(cnap_config("manual_gaussian", executor="erdos_renyi", **pretraining))
    key = jax.random.PRNGKey(1)
    alone = jax.jit(mine.init)(key)
    shared = jax.jit(mine.init)(key, jax.jit(other.pretrained)(key))
    for a, b in zip(jax.tree.leaves((alone.params, alone.obs_stats)), jax.tree.leaves((shared.params, shared.obs_stats))):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    with pytest.raises(ConfigError, match="pretrain_episodes"):
        make_train(cnap_config()).pretrained(key)


def test_expand_all_over_the_limit_is_refused():
    with pytest.raises(ConfigError, match="expand_all_limit"):
        make_train(cnap_config("expand_all", num_bins=11, expand_all_limit=10))


def test_sampler_lanes_train_each_seed_as_its_sampler_alone():
    samplers_in_lanes = ("manual_gaussian", "learned_sampling")
    config = dataclasses.replace(cnap_config(lane_samplers=samplers_in_lanes), num_seeds=2)
    assert {name: list(seeds) for name, seeds in config.seeds_by_sampler().items()} == {"manual_gaussian": [0], "learned_sampling": [1]}
    assert config_from_json(json.loads(json.dumps(config_to_json(config)))) == config  # Tuples survive config.json.
    # Every lane has the keys of a one-sampler run of its seeds.
    one_sampler = dataclasses.replace(config, agent=dataclasses.replace(config.agent, lane_samplers=()), num_seeds=1)
    np.testing.assert_array_equal(train_keys(config), np.tile(train_keys(one_sampler), (2, 1)))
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


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(lane_samplers=("manual_gaussian", "expand_all")), "other than expand_all"),
        (dict(lane_samplers=("manual_gaussian",)), "at least two"),
        (dict(kind="ppo", lane_samplers=("manual_gaussian", "uniform")), "cnap agent"),
        (dict(lane_samplers=("manual_gaussian", "uniform", "reuse_policy")), "multiple of the 3"),
        (dict(lane_samplers=("uniform", "uniform")), "must not repeat"),
    ],
)
def test_bad_sampler_lanes_are_refused(changes, message):
    with pytest.raises(ConfigError, match=message):
        make_train(dataclasses.replace(cnap_config(**changes), num_seeds=2))


def test_a_lanes_trainer_needs_each_seed_s_lane():
    trainer = make_train(dataclasses.replace(cnap_config(lane_samplers=("manual_gaussian", "uniform")), num_seeds=2))
    with pytest.raises(ConfigError, match="init_seeds"):
        jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    with pytest.raises(ConfigError, match="multiple"):
        trainer.lanes(3)


def test_zeroed_executor_output_keeps_cnap_s_parameters_and_the_heads_read_z_and_zeros():
    trainer, zeroed = make_train(cnap_config("expand_all")), make_train(cnap_config("expand_all", planning="zeroed"))
    key, obs = jax.random.PRNGKey(2), jnp.array([0.3, -0.01])
    params = trainer.agent.init(key, 2)
    chex.assert_trees_all_equal(params, zeroed.agent.init(key, 2))
    output = zeroed.agent.apply(params, obs, key)
    z = trainer.agent.network.apply(params, obs, method=lambda module, o: module.encoder(o))
    logits, value = trainer.agent.network.apply(params, jnp.concatenate([z, jnp.zeros_like(z)]), method=lambda module, f: module.heads(f))
    np.testing.assert_allclose(output.logits, logits, rtol=1e-6)
    np.testing.assert_allclose(output.value, value, rtol=1e-6)
    assert not np.allclose(trainer.agent.apply(params, obs, key).logits, output.logits)


def test_planning_none_is_the_baseline_on_z_with_the_transe_loss_and_pretraining():
    trainer = make_train(cnap_config("expand_all", planning="none", pretrain_episodes=3, pretrain_epochs=1, pretrain_minibatch_size=4))
    params = trainer.agent.init(jax.random.PRNGKey(0), 2)
    assert set(params["params"]) == {"encoder", "transition", "heads"}
    assert params["params"]["heads"]["policy"]["kernel"].shape == (8, 5)
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert np.isfinite(metrics["loss/transition_pos"]).all() and (metrics["loss/transition_pos"] > 0).all()
    assert np.isfinite(metrics["loss/total"]).all()


def test_planning_ablations_need_the_cnap_agent():
    config = cnap_config(planning="zeroed")
    with pytest.raises(ConfigError, match="agent.planning"):
        make_train(dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="ppo")))
    with pytest.raises(ConfigError, match="agent.planning"):
        make_train(cnap_config(planning="off"))
