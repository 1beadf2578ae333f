"""The processor's two aggregation paths, the executor, and the shipped executors' processors."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.executors import SHIPPED_EXECUTORS
from cnap_jax.gnn_executor.graphs import dense_transitions, generate_mdp, graph_from_dense
from cnap_jax.gnn_executor.processor import Executor, Processor, init_executor, processor_params_of, tree_step
from cnap_jax.gnn_executor.storage import load_executor

HIDDEN = 8

# Jitted: eager Flax and graph code compiles every op on its own.
apply_processor = jax.jit(Processor(HIDDEN).apply, static_argnames="method")
apply_executor = jax.jit(Executor(HIDDEN).apply)
generate = jax.jit(generate_mdp, static_argnums=(1, 2, 3))


@pytest.fixture(scope="module")
def processor_params():
    return processor_params_of(init_executor(jax.random.key(0), HIDDEN))


def random_tree_level(key, num_parents, num_children):
    parent_key, child_key, edge_key = jax.random.split(key, 3)
    return (
        jax.random.normal(parent_key, (num_parents, HIDDEN)),
        jax.random.normal(child_key, (num_parents, num_children, HIDDEN)),
        jax.random.normal(edge_key, (num_parents, num_children, HIDDEN)),
    )


def tree_as_graph(parent_h, child_h, edge_h, child_mask, key):
    """The tree level as a padded graph with child -> parent edges in shuffled order,
    an extra node without incoming edges, and padding edges full of garbage."""
    num_parents, num_children = child_mask.shape
    num_tree_edges = num_parents * num_children
    isolated_h = jnp.ones((1, HIDDEN))
    node_h = jnp.concatenate([parent_h, child_h.reshape(num_tree_edges, HIDDEN), isolated_h])
    senders = num_parents + jnp.arange(num_tree_edges)
    receivers = jnp.repeat(jnp.arange(num_parents), num_children)
    edge_mask = child_mask.reshape(-1)
    order = jax.random.permutation(key, num_tree_edges)
    num_padding = 3
    return (
        node_h,
        jnp.concatenate([edge_h.reshape(num_tree_edges, HIDDEN)[order], 1e3 * jnp.ones((num_padding, HIDDEN))]),
        jnp.concatenate([senders[order], jnp.zeros(num_padding, jnp.int32)]),
        jnp.concatenate([receivers[order], jnp.full(num_padding, node_h.shape[0] - 1)]),
        jnp.concatenate([edge_mask[order], jnp.zeros(num_padding, bool)]),
    )


def test_segment_max_and_dense_tree_paths_agree(processor_params):
    parent_h, child_h, edge_h = random_tree_level(jax.random.key(1), 6, 4)
    all_children = jnp.ones((6, 4), bool)
    graph = tree_as_graph(parent_h, child_h, edge_h, all_children, jax.random.key(2))
    on_graph = apply_processor(processor_params, *graph)
    on_tree = jax.jit(tree_step)(processor_params, parent_h, child_h, edge_h)
    assert on_tree.shape == (6, HIDDEN)
    np.testing.assert_allclose(on_graph[:6], on_tree, rtol=1e-5, atol=1e-5)

    # A node without incoming edges aggregates 0: it is only layer-normalized,
    # and the padding edges aimed at it change nothing.
    layer_norm = processor_params["params"]["layer_norm"]
    isolated = graph[0][-1]
    normalized = (isolated - isolated.mean()) / jnp.sqrt(isolated.var() + 1e-6)
    np.testing.assert_allclose(
        on_graph[-1], normalized * layer_norm["scale"] + layer_norm["bias"], rtol=1e-5, atol=1e-5
    )


def test_masked_children_match_masked_edges(processor_params):
    parent_h, child_h, edge_h = random_tree_level(jax.random.key(3), 5, 3)
    child_mask = jnp.array([[1, 1, 1], [1, 0, 1], [0, 0, 1], [0, 0, 0], [1, 1, 0]], bool)
    graph = tree_as_graph(parent_h, child_h, edge_h, child_mask, jax.random.key(4))
    on_graph = apply_processor(processor_params, *graph)
    on_tree = apply_processor(processor_params, parent_h, child_h, edge_h, child_mask, method=Processor.tree)
    np.testing.assert_allclose(on_graph[:5], on_tree, rtol=1e-5, atol=1e-5)
    # Masked children do not matter, whatever their latents.
    garbage = jnp.where(child_mask[..., None], child_h, 1e3)
    on_garbage = apply_processor(processor_params, parent_h, garbage, edge_h, child_mask, method=Processor.tree)
    np.testing.assert_allclose(on_garbage, on_tree, rtol=1e-6)


def test_tree_step_takes_one_parent_or_many(processor_params):
    parent_h, child_h, edge_h = random_tree_level(jax.random.key(5), 3, 2)
    many = jax.jit(tree_step)(processor_params, parent_h, child_h, edge_h)
    one = jax.jit(tree_step)(processor_params, parent_h[1], child_h[1], edge_h[1])
    assert one.shape == (HIDDEN,)
    np.testing.assert_allclose(one, many[1], rtol=1e-6)


def test_executor_masks_padding_and_is_equivariant():
    params = init_executor(jax.random.key(6), HIDDEN)
    graph = generate(jax.random.key(7), "erdos_renyi", 6, 3, num_states=5)
    values = jnp.arange(6.0)
    predicted = apply_executor(params, graph, values)
    assert predicted.shape == (6,) and predicted[5] == 0.0

    # Renumbering the real states renumbers the predictions; the padding state stays last.
    permutation = jnp.array([3, 0, 4, 1, 2, 5])
    transitions = dense_transitions(graph)[permutation][:, :, permutation]
    renumbered = jax.jit(graph_from_dense, static_argnums=3)(
        transitions, graph.nodes[permutation], graph.discount, graph.edges.shape[0], graph.node_mask
    )
    np.testing.assert_allclose(
        apply_executor(params, renumbered, values[permutation]), predicted[permutation], rtol=1e-5
    )


@pytest.mark.parametrize("name", SHIPPED_EXECUTORS)
def test_shipped_executors_load(name):
    processor, manifest = load_executor(name)
    assert manifest["graph_type"] == name
    hidden = manifest["hidden"]
    parent_h, child_h, edge_h = (jnp.ones((2, hidden)), jnp.ones((2, 3, hidden)), jnp.zeros((2, 3, hidden)))
    assert tree_step(processor, parent_h, child_h, edge_h).shape == (2, hidden)
