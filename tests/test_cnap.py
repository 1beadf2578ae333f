"""CNAP's agent: every sampler's outputs, the planning tree, its execution, gradients, the transition loss, planning ablations."""

import functools

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from cnap_jax.agents.cnap import CNAPAgent, CNAPNetwork, SharedInputDense, TreeSpec, execute_tree
from cnap_jax.agents.samplers import SAMPLERS
from cnap_jax.gnn_executor.processor import Processor, init_executor, processor_params_of
from cnap_jax.training.loop import make_train
from tiny_runs import cnap_config


@pytest.fixture(scope="module")
def processor():
    """An untrained processor of 50 hidden units: the tests check CNAP's shapes and paths, not its planning."""
    return processor_params_of(init_executor(jax.random.PRNGKey(0), 50))


def make_agent(processor, sampler="manual_gaussian", action_dim=2, num_bins=5, num_neighbours=3, depth=2, samplers=None):
    """`samplers`, if given, are lanes (see `CNAPNetwork`) and `sampler` is unused."""
    if sampler == "expand_all":
        num_neighbours = num_bins**action_dim
    tree = TreeSpec(action_dim, num_bins, num_neighbours, depth, samplers or (sampler,), gumbel_temperature=1.0, gamma=0.99)
    network = CNAPNetwork(tree=tree, hidden_size=8, embedding_size=6, transition_hidden_size=8, executor_hidden_size=50)
    return CNAPAgent(network, processor, transition_coef=1e-3, transition_hinge=1.0, transition_sigma=0.5)


def assert_finite_output(output):
    assert output.logits.shape == (2, 5)
    assert output.value.shape == ()
    assert np.isfinite(output.logits).all() and np.isfinite(output.value)
    for value in output.aux.values():
        assert np.isfinite(value)


# Expand-all jitted (its K differs from the others'); op-by-op (slow to dispatch) for one
# parameter-free and one learned sampler. The other samplers: next test.
@pytest.mark.parametrize("sampler, jit", [("expand_all", True), ("manual_gaussian", False), ("learned_sampling", False)])
def test_sampler_gives_finite_outputs(sampler, jit, processor):
    agent = make_agent(processor, sampler, depth=1 if sampler == "expand_all" else 2)
    params = agent.init(jax.random.PRNGKey(1), 4)
    apply = jax.jit(agent.apply) if jit else agent.apply
    assert_finite_output(apply(params, jnp.linspace(-1, 1, 4), jax.random.PRNGKey(2)))


def test_every_other_sampler_gives_finite_outputs_as_a_lane_of_one_program(processor):
    """Each lane plans with its sampler alone (`CNAPNetwork`), and one compilation serves them all."""
    lane_samplers = tuple(name for name, spec in SAMPLERS.items() if not spec.expands_every_action)
    agent = make_agent(processor, samplers=lane_samplers)
    apply = jax.jit(agent.apply)
    for lane in range(len(lane_samplers)):
        params = agent.init(jax.random.PRNGKey(1), 4, lane)
        assert_finite_output(apply(params, jnp.linspace(-1, 1, 4), jax.random.PRNGKey(2)))


def test_tree_children_hang_under_their_parents(processor):
    agent = make_agent(processor, "uniform", num_neighbours=3, depth=2)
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


def test_dense_tree_execution_matches_segment_max_graph(processor):
    """The dense path on a hand-built 2-level tree equals the padded-graph path."""
    K, H = 2, 50
    rng = np.random.default_rng(0)
    node_latents = [jnp.asarray(rng.normal(size=(K**l, H)), jnp.float32) for l in range(3)]
    edge_latents = [jnp.asarray(rng.normal(size=(K**l, K, H)), jnp.float32) for l in range(2)]
    dense = execute_tree(processor, node_latents, edge_latents)

    # Nodes: root 0, level 1: 1..2, level 2: 3..6; node 1 + j of level 1 has children 3 + 2j, 4 + 2j.
    nodes = jnp.concatenate(node_latents)
    senders = jnp.array([1, 2, 3, 4, 5, 6])
    receivers = jnp.array([0, 0, 1, 1, 2, 2])
    edges = jnp.concatenate([edge_latents[0].reshape(-1, H), edge_latents[1].reshape(-1, H)])
    graph_processor = Processor(hidden=H)
    for _ in range(2):
        nodes = graph_processor.apply(processor, nodes, edges, senders, receivers, jnp.ones(6, bool))
    np.testing.assert_allclose(dense, nodes[0], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("sampler, names", [("learned_gaussian", ("sampler_mean", "sampler_std")), ("learned_sampling", ("sampler_logits",)), ("reuse_policy", ("heads",))])
def test_learned_samplers_receive_gradients(sampler, names, processor):
    agent = make_agent(processor, sampler, depth=1)
    params = agent.init(jax.random.PRNGKey(1), 4)

    def value(params):
        return agent.apply(params, jnp.linspace(-1, 1, 4), jax.random.PRNGKey(3)).value

    grads = jax.jit(jax.grad(value))(params)["params"]  # Compiled: seconds faster than op by op.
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


def test_transition_loss_falls_on_known_dynamics(processor):
    agent = make_agent(processor, depth=1)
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


def test_zeroed_executor_output_keeps_cnap_s_parameters_and_the_heads_read_z_and_zeros():
    trainer, zeroed = make_train(cnap_config("expand_all")), make_train(cnap_config("expand_all", planning="zeroed"))
    key, obs = jax.random.PRNGKey(2), jnp.array([0.3, -0.01])
    params = jax.jit(trainer.agent.init, static_argnums=1)(key, 2)
    chex.assert_trees_all_equal(params, jax.jit(zeroed.agent.init, static_argnums=1)(key, 2))

    @jax.jit  # One program: op by op, CNAP takes seconds to dispatch.
    def outputs(params):
        z = trainer.agent.network.apply(params, obs, method=lambda module, o: module.encoder(o))
        on_z_and_zeros = trainer.agent.network.apply(params, jnp.concatenate([z, jnp.zeros_like(z)]), method=lambda module, f: module.heads(f))
        return zeroed.agent.apply(params, obs, key), on_z_and_zeros, trainer.agent.apply(params, obs, key)

    output, (logits, value), planned = outputs(params)
    np.testing.assert_allclose(output.logits, logits, rtol=1e-6)
    np.testing.assert_allclose(output.value, value, rtol=1e-6)
    assert not np.allclose(planned.logits, output.logits)


def test_planning_none_is_the_baseline_on_z_with_the_transe_loss_and_pretraining():
    trainer = make_train(cnap_config("expand_all", planning="none", pretrain_episodes=3, pretrain_epochs=1, pretrain_minibatch_size=4))
    params = jax.eval_shape(functools.partial(trainer.agent.init, observation_size=2), jax.random.PRNGKey(0))
    assert set(params["params"]) == {"encoder", "transition", "heads"}
    assert params["params"]["heads"]["policy"]["kernel"].shape == (8, 5)
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert np.isfinite(metrics["loss/transition_pos"]).all() and (metrics["loss/transition_pos"] > 0).all()
    assert np.isfinite(metrics["loss/total"]).all()
