"""Pretrains a value-iteration executor on random MDPs, and evaluates executors.

``python -m cnap_jax.pretrain --graph erdos_renyi`` (or ``--graph binary``, or
``--graph cartpole_tree``: the authors' one fixed cartpole graph, ``gnn_executor.graphs.cartpole_tree_mdp``)
trains an :class:`~cnap_jax.gnn_executor.processor.Executor` teacher-forced per value-iteration
step: every update draws fresh random MDPs (with 2 to 8 actions for Erdős–Rényi),
computes their exact value-iteration trajectories ``v_0 .. v_T``, and draws steps
``t`` whose input is ``v_t`` and whose target is ``v_{t+1}``. The loss is the MSE,
the optimizer Adam, and the whole update is jitted. Gaussian noise is added to the
inputs (``--input-noise``), the target then being the exact Bellman backup of the
noisy input: the executor learns the backup around the trajectories too, so that
its errors do not compound when it is rolled out on its own predictions (without
noise, rolled-out accuracy fell to 89-95% in our runs, and teacher-forced accuracy
was no better). The command then measures the executor on held-out MDPs and writes an
orbax checkpoint and a JSON manifest, by default into ``./executors/<graph>`` (with the
shipped executor's options, it reproduces the one in ``cnap_jax/executors/<graph>``).

Evaluation (``evaluate``) compares predicted values with exact value iteration at
every step ``t = 1 .. T``, both teacher-forced (input the exact ``v_{t-1}``) and
rolled out (input the executor's own previous prediction, from ``v_0 = 0``), by
the mean squared error over states and by the accuracy of the greedy policy read
from the predicted values with the true model, against the greedy policy of the
exact ``v_t``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tqdm

from cnap_jax.config import ConfigError
from cnap_jax.executors import SHIPPED_EXECUTORS
from cnap_jax.gnn_executor.graphs import MDPGraph, cartpole_tree_mdp, cartpole_tree_tables, generate_mdp
from cnap_jax.gnn_executor.processor import Executor, init_executor
from cnap_jax.gnn_executor.value_iteration import bellman_backup, greedy_policy, value_iteration

# Float32 matrix products on accelerators too, whose default TF32 rounding (about
# 1e-3) is coarser than the value errors that decide the policy accuracy. CPUs
# compute in float32 anyway.
MATMUL_PRECISION = "highest"

GraphName = Literal[tuple(SHIPPED_EXECUTORS)]
"""The graph types pretraining knows: one per shipped executor, which each reproduces."""


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Pretraining of a value-iteration executor."""

    graph: GraphName = "erdos_renyi"
    """Type of the random training MDPs; cartpole_tree is one fixed MDP, the authors' CNAP-B graph."""
    out: Path | None = None
    """Directory for the checkpoint and manifest; None: ./executors/<graph> (the package's own, cnap_jax/executors/<graph>, only when named)."""
    seed: int = 0
    """Seed of the parameters, the training MDPs and the held-out MDPs."""
    num_states: int = 20
    """States of every training MDP; unused by cartpole_tree, whose tree fixes them (1679)."""
    num_actions: int | None = None
    """Most actions of a training MDP; None: 8 for erdos_renyi (the authors' setting), 2 for binary (its only one)."""
    min_actions: int = 2
    """Fewest actions of a training MDP; each draws its number uniformly from [min_actions, num_actions]."""
    edge_probability: float = 0.5
    """Probability that an (s, a) of an Erdős–Rényi MDP can lead to a given s'."""
    discount: float = 0.9
    """Discount factor gamma of the MDPs."""
    vi_steps: int = 100
    """T, the value-iteration steps of every trajectory (trained on and evaluated over)."""
    vi_tolerance: float = 0.0
    """Value iteration stops early once no value changes by more than this; 0 runs all T steps."""
    hidden: int = 50
    """H, the width of the executor's latents."""
    learning_rate: float = 5e-3
    """Peak Adam learning rate, decayed to 0 by a cosine schedule."""
    train_steps: int = 2000
    """Adam updates."""
    graphs_per_batch: int = 16
    """Random MDPs drawn for every update."""
    samples_per_graph: int = 16
    """Value-iteration steps t drawn from each MDP's trajectory for every update."""
    updates_per_call: int = 100
    """Updates run by one jitted call, between progress-bar refreshes."""
    input_noise: float = 1.0
    """Std of Gaussian noise added to the input values v_t; the target is the exact backup of the noisy input."""
    eval_graphs: int = 32
    """Held-out MDPs (of the training type and size) whose metrics go into the manifest."""

    def __post_init__(self):
        minimums = {
            "num_states": 2,
            "min_actions": 1,
            "vi_steps": 1,
            "hidden": 1,
            "train_steps": 1,
            "graphs_per_batch": 1,
            "samples_per_graph": 1,
            "updates_per_call": 1,
            "eval_graphs": 1,
        }
        for field, minimum in minimums.items():
            if getattr(self, field) < minimum:
                raise ConfigError(f"{field} must be at least {minimum}, got {getattr(self, field)}.")
        spec = SHIPPED_EXECUTORS[self.graph]
        if spec.exact_actions and (self.actions, self.min_actions) != (spec.num_actions, spec.num_actions):
            raise ConfigError(
                f"num_actions and min_actions must be {spec.num_actions} for {self.graph} graphs, "
                f"got {self.actions} and {self.min_actions}."
            )
        if self.actions < self.min_actions:
            raise ConfigError(f"num_actions must be at least min_actions ({self.min_actions}), got {self.actions}.")
        if not 0.0 < self.edge_probability <= 1.0:
            raise ConfigError(f"edge_probability must be in (0, 1], got {self.edge_probability}.")
        if not 0.0 < self.discount < 1.0:
            raise ConfigError(f"discount must be in (0, 1), got {self.discount}.")
        if not 0.0 < self.learning_rate < math.inf:
            raise ConfigError(f"learning_rate must be positive and finite, got {self.learning_rate}.")
        for field in ("vi_tolerance", "input_noise"):
            if not 0.0 <= getattr(self, field) < math.inf:
                raise ConfigError(f"{field} must be non-negative and finite, got {getattr(self, field)}.")
        if self.train_steps % self.updates_per_call:
            raise ConfigError(
                f"train_steps ({self.train_steps}) must be a multiple of updates_per_call ({self.updates_per_call})."
            )

    @property
    def actions(self) -> int:
        """The number of actions of the training MDPs."""
        return SHIPPED_EXECUTORS[self.graph].num_actions if self.num_actions is None else self.num_actions

    @property
    def states(self) -> int:
        """The number of states of the training MDPs."""
        return len(cartpole_tree_tables()[0]) if self.graph == "cartpole_tree" else self.num_states

    @property
    def out_dir(self) -> Path:
        """Where the executor is written."""
        return Path("executors") / self.graph if self.out is None else self.out


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 7))
def sample_graphs(
    key: jax.Array,
    graph_type: str,
    num_graphs: int,
    num_states: int,
    num_actions: int,
    edge_probability: float,
    discount: float,
    min_actions: int | None = None,
) -> MDPGraph:
    """A batch of random MDPs (leading axis of every field).

    Each has ``num_states`` states and ``num_actions`` action slots, of which a
    uniformly drawn number in [min_actions, num_actions] are real (all if None);
    ``cartpole_tree`` gives copies of its one MDP, whatever the sizes and the key.
    """
    if graph_type == "cartpole_tree":
        graph = cartpole_tree_mdp(discount)
        return jax.tree.map(lambda leaf: jnp.broadcast_to(leaf, (num_graphs,) + leaf.shape), graph)
    graph_keys, actions_key = jax.random.split(key)
    low = num_actions if min_actions is None else min_actions
    real_actions = jax.random.randint(actions_key, (num_graphs,), low, num_actions + 1)
    return jax.vmap(
        lambda graph_key, graph_actions: generate_mdp(
            graph_key,
            graph_type,
            num_states,
            num_actions,
            num_actions=graph_actions,
            edge_probability=edge_probability,
            discount=discount,
        )
    )(jax.random.split(graph_keys, num_graphs), real_actions)


def teacher_forced_batch(
    key: jax.Array, config: PretrainConfig
) -> tuple[MDPGraph, jax.Array, jax.Array]:
    """Fresh training MDPs with value-iteration steps drawn from their trajectories.

    Returns:
      graphs: B MDPs.
      inputs: [B, K, S] v_t for K random steps t per MDP, plus ``input_noise``.
      targets: [B, K, S] the exact Bellman backups of the inputs: v_{t+1} without noise.
    """
    graphs_key, steps_key, noise_key = jax.random.split(key, 3)
    graphs = sample_graphs(
        graphs_key,
        config.graph,
        config.graphs_per_batch,
        config.states,
        config.actions,
        config.edge_probability,
        config.discount,
        config.min_actions,
    )
    trajectories, _ = jax.vmap(lambda graph: value_iteration(graph, config.vi_steps, config.vi_tolerance))(graphs)
    steps = jax.random.randint(steps_key, (config.graphs_per_batch, config.samples_per_graph, 1), 0, config.vi_steps)
    inputs = jnp.take_along_axis(trajectories, steps, axis=1)
    inputs = inputs + config.input_noise * jax.random.normal(noise_key, inputs.shape)
    inputs = jnp.where(graphs.node_mask[:, None, :], inputs, 0.0)
    targets = jax.vmap(jax.vmap(bellman_backup, in_axes=(None, 0)))(graphs, inputs)
    return graphs, inputs, targets


def predict_steps(executor_params: Any, graph: MDPGraph, values: jax.Array) -> jax.Array:
    """Teacher-forced predictions: [K, S] inputs v_t -> [K, S] predicted v_{t+1}."""
    executor = Executor(hidden=executor_params["params"]["value_encoder"]["kernel"].shape[-1])
    return jax.vmap(lambda step_values: executor.apply(executor_params, graph, step_values))(values)


def rollout(executor_params: Any, graph: MDPGraph, num_steps: int) -> jax.Array:
    """The executor iterated on its own predictions from v_0 = 0: [T + 1, S]."""
    initial = jnp.zeros((graph.num_states,), jnp.float32)

    def step(values, _):
        next_values = predict_steps(executor_params, graph, values[None])[0]
        return next_values, next_values

    _, predictions = jax.lax.scan(step, initial, None, length=num_steps)
    return jnp.concatenate([initial[None], predictions])


def masked_mse(graphs: MDPGraph, predictions: jax.Array, targets: jax.Array) -> jax.Array:
    """Mean squared error over real states: predictions and targets [B, K, S]."""
    mask = jnp.broadcast_to(graphs.node_mask[:, None, :], predictions.shape)
    return jnp.sum(jnp.where(mask, (predictions - targets) ** 2, 0.0)) / jnp.sum(mask)


def train(config: PretrainConfig, show_progress: bool = True) -> tuple[Any, list[float]]:
    """Trains an executor.

    Args:
      config: the pretraining settings.
      show_progress: whether to draw a progress bar.

    Returns:
      (executor_params, losses): the trained variables and the mean training loss
      of every jitted call of ``updates_per_call`` updates.
    """
    init_key, data_key, _ = pretraining_keys(config.seed)
    params = init_executor(init_key, config.hidden)
    schedule = optax.cosine_decay_schedule(config.learning_rate, config.train_steps)
    optimizer = optax.adam(schedule)
    opt_state = optimizer.init(params)

    def loss_fn(params, graphs, inputs, targets):
        predictions = jax.vmap(predict_steps, in_axes=(None, 0, 0))(params, graphs, inputs)
        return masked_mse(graphs, predictions, targets)

    def update(carry, step):
        params, opt_state = carry
        batch = teacher_forced_batch(jax.random.fold_in(data_key, step), config)
        loss, grads = jax.value_and_grad(loss_fn)(params, *batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    @jax.jit
    def run_updates(params, opt_state, first_step):
        steps = first_step + jnp.arange(config.updates_per_call)
        (params, opt_state), losses = jax.lax.scan(update, (params, opt_state), steps)
        return params, opt_state, jnp.mean(losses)

    losses = []
    num_calls = config.train_steps // config.updates_per_call
    bar = tqdm.tqdm(total=num_calls * config.updates_per_call, desc="pretrain", unit="step", disable=not show_progress)
    with bar, jax.default_matmul_precision(MATMUL_PRECISION):
        for call in range(num_calls):
            params, opt_state, loss = run_updates(params, opt_state, call * config.updates_per_call)
            losses.append(float(loss))
            bar.update(config.updates_per_call)
            bar.set_postfix(loss=f"{losses[-1]:.2e}")
    return params, losses


def evaluate(executor_params: Any, graphs: MDPGraph, num_steps: int, tolerance: float = 0.0) -> dict:
    """Compares the executor with exact value iteration on a batch of MDPs.

    Args:
      executor_params: the Executor's variables.
      graphs: B MDPs of one padded size.
      num_steps: T, the value-iteration steps compared.
      tolerance: value iteration's early-stopping tolerance.

    Returns:
      ``{"teacher_forced": m, "rollout": m}`` where each ``m`` holds ``mse`` and
      ``accuracy``, [T] numpy arrays over steps t = 1 .. T, pooled over the real
      states of all MDPs.
    """
    with jax.default_matmul_precision(MATMUL_PRECISION):
        sums = _evaluation_sums(executor_params, graphs, num_steps, tolerance)
    num_real_states = float(jnp.sum(graphs.node_mask))
    return {
        mode: {
            metric: np.asarray(jnp.sum(per_graph, axis=0)) / num_real_states
            for metric, per_graph in mode_sums.items()
        }
        for mode, mode_sums in sums.items()
    }


@functools.partial(jax.jit, static_argnums=2)
def _evaluation_sums(executor_params: Any, graphs: MDPGraph, num_steps: int, tolerance: float) -> dict:
    """Per-MDP sums over real states of squared errors and correct actions: [B, T] each."""

    def per_graph(graph):
        exact, _ = value_iteration(graph, num_steps, tolerance)
        exact_policy = jax.vmap(greedy_policy, in_axes=(None, 0))(graph, exact[1:])
        predicted = {
            "teacher_forced": predict_steps(executor_params, graph, exact[:-1]),
            "rollout": rollout(executor_params, graph, num_steps)[1:],
        }
        sums = {}
        for mode, values in predicted.items():
            policy = jax.vmap(greedy_policy, in_axes=(None, 0))(graph, values)
            sums[mode] = {
                "mse": jnp.sum(jnp.where(graph.node_mask, (values - exact[1:]) ** 2, 0.0), axis=-1),
                "accuracy": jnp.sum(graph.node_mask & (policy == exact_policy), axis=-1),
            }
        return sums

    # One MDP at a time bounds the memory of large graphs; each is vmapped over steps.
    return jax.lax.map(per_graph, graphs)


def summarize(metrics: dict) -> dict:
    """Scalar summary of ``evaluate``'s output: last-step and mean-over-steps values."""
    return {
        mode: {
            "last_step_mse": float(mode_metrics["mse"][-1]),
            "mean_mse": float(np.mean(mode_metrics["mse"])),
            "last_step_accuracy": float(mode_metrics["accuracy"][-1]),
        }
        for mode, mode_metrics in metrics.items()
    }


def pretraining_keys(seed: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The keys of the executor's initialization, of its training data and of its held-out MDPs: `split(key(seed), 3)`.

    Split, not folded in: `fold_in(key(seed), 1)` for the held-out MDPs would be the training
    data's key (`fold_in(k, i) == split(k, n)[i]`).
    """
    init_key, data_key, held_out_key = jax.random.split(jax.random.key(seed), 3)
    return init_key, data_key, held_out_key


HELD_OUT_KEY = "split(key({seed}), 3)[2]"
"""How the manifest names the held-out MDPs' key."""


def held_out_graphs(config: PretrainConfig) -> MDPGraph:
    """The manifest's held-out MDPs: training type and size, a key apart from training's."""
    return sample_graphs(
        pretraining_keys(config.seed)[2],
        config.graph,
        config.eval_graphs,
        config.states,
        config.actions,
        config.edge_probability,
        config.discount,
    )
