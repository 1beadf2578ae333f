"""Evaluates the shipped executors on held-out MDPs; writes benchmarks/EXECUTOR_RESULTS.md.

    python benchmarks/executor_eval.py [--executors erdos_renyi binary] [--out PATH]

Every executor is measured on held-out MDPs of every graph type at 20 states x 5
actions, 50 x 10 and 100 x 20 (binary graphs have their two actions), over the
executor's number of value-iteration steps: the mean squared error of the values
and the accuracy of the greedy policy read from them, against exact value
iteration, teacher-forced and rolled out (see ``cnap_jax.pretrain``).
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import jax
import tyro

from cnap_jax.executors import SHIPPED_EXECUTORS
from cnap_jax.gnn_executor.graphs import BINARY_NUM_ACTIONS, GRAPH_TYPES
from cnap_jax.gnn_executor.imitation import evaluate, sample_graphs, summarize
from cnap_jax.gnn_executor.storage import restore_executor

SIZES = ((20, 5), (50, 10), (100, 20))


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluation of pretrained executors."""

    executors: tuple[str, ...] = tuple(name for name, spec in SHIPPED_EXECUTORS.items() if not spec.fixed_mdp)
    """Names of the shipped executors to evaluate; default: those pre-trained on random MDPs."""
    graph_types: tuple[str, ...] = GRAPH_TYPES
    """Types of the held-out MDPs."""
    states_per_cell: int = 5000
    """States in the held-out MDPs of one table cell (so 250 MDPs of 20 states, 50 of 100)."""
    seed: int = 12345
    """Seed of the held-out MDPs, apart from every training seed."""
    out: Path = Path(__file__).resolve().parent / "EXECUTOR_RESULTS.md"
    """The Markdown file written."""


def machine() -> str:
    """The device, CPU model, core count and versions, in one line."""
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []
    models = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    cpu = models[0] if models else platform.processor() or platform.machine()
    return (
        f"{jax.devices()[0].device_kind} ({cpu}, {os.cpu_count()} cores), "
        f"Python {platform.python_version()}, jax {jax.__version__}"
    )


def action_range(manifest: dict) -> str:
    """The training MDPs' numbers of actions: "2 to 8", or "2" when they all had 2."""
    fewest, most = manifest["config"]["min_actions"], manifest["num_actions"]
    return str(most) if fewest == most else f"{fewest} to {most}"


def evaluate_cell(params, graph_type: str, num_states: int, num_actions: int, config: EvalConfig, manifest: dict):
    """Summarized metrics of one executor on one graph type and size."""
    train_config = manifest["config"]
    key = jax.random.fold_in(jax.random.key(config.seed), GRAPH_TYPES.index(graph_type) * 1000 + num_states)
    graphs = sample_graphs(
        key,
        graph_type,
        max(1, config.states_per_cell // num_states),
        num_states,
        num_actions,
        train_config["edge_probability"],
        train_config["discount"],
    )
    return summarize(evaluate(params, graphs, train_config["vi_steps"], train_config["vi_tolerance"]))


def main(config: EvalConfig) -> None:
    started = datetime.datetime.now(datetime.UTC)
    executors = {name: restore_executor(name) for name in config.executors}
    lines = [
        "# Executor evaluation",
        "",
        f"- Date: {started:%Y-%m-%d %H:%M} UTC",
        f"- Machine: {machine()}",
        f"- Command: `{shlex.join(['python', *sys.argv])}`",
        "",
        "Held-out MDPs never seen in training (their own seed), "
        f"{config.states_per_cell} states per cell; T value-iteration steps from v_0 = 0.",
        "MSE: mean squared error of the values at the last step T (in brackets: averaged over steps 1..T).",
        "Accuracy: share of states whose greedy policy, read from the values with the true model,",
        "matches the greedy policy of exact value iteration, at the last step T.",
        "TF (teacher-forced): every step starts from the exact v_{t-1}; rollout: from the executor's own",
        "previous prediction. Binary MDPs have exactly 2 actions, so their sizes read 20 x 2 etc.",
        "Anchor: the authors report 96.5%-99.45% last-step policy accuracy over these sizes.",
        "",
        "## Pretraining",
        "",
        "| executor | command | updates | wall time (of it training) | device | held-out TF / rollout accuracy |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, (_, manifest) in executors.items():
        held_out = manifest["held_out"]["metrics"]
        lines.append(
            f"| `{name}` | `{manifest['command']}` | {manifest['train_steps']} "
            f"| {manifest['wall_seconds']} s ({manifest['train_seconds']} s) | {manifest['device']} "
            f"| {100 * held_out['teacher_forced']['last_step_accuracy']:.2f}% / "
            f"{100 * held_out['rollout']['last_step_accuracy']:.2f}% on {manifest['held_out']['graphs']} |"
        )
    lines.append("")
    for name, (params, manifest) in executors.items():
        lines += [
            f"## Executor `{name}`",
            "",
            f"Trained on {manifest['graph_type']} MDPs of {manifest['num_states']} states and "
            f"{action_range(manifest)} actions; T = {manifest['config']['vi_steps']} steps.",
            "",
            "| graph | states x actions | TF MSE last (mean) | TF accuracy "
            "| rollout MSE last (mean) | rollout accuracy |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for graph_type in config.graph_types:
            for num_states, num_actions in SIZES:
                num_actions = BINARY_NUM_ACTIONS if graph_type == "binary" else num_actions
                cell_start = time.perf_counter()
                metrics = evaluate_cell(params, graph_type, num_states, num_actions, config, manifest)
                teacher, rollout = metrics["teacher_forced"], metrics["rollout"]
                lines.append(
                    f"| {graph_type} | {num_states} x {num_actions} "
                    f"| {teacher['last_step_mse']:.2e} ({teacher['mean_mse']:.2e}) "
                    f"| {100 * teacher['last_step_accuracy']:.2f}% "
                    f"| {rollout['last_step_mse']:.2e} ({rollout['mean_mse']:.2e}) "
                    f"| {100 * rollout['last_step_accuracy']:.2f}% |"
                )
                print(lines[-1], f"({time.perf_counter() - cell_start:.0f} s)", flush=True)
        lines.append("")
    elapsed = datetime.datetime.now(datetime.UTC) - started
    lines.append(f"Evaluation took {elapsed.total_seconds():.0f} s.")
    config.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {config.out}")


if __name__ == "__main__":
    main(tyro.cli(EvalConfig))
