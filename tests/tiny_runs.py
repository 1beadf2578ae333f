"""Tiny configs and runs shared by the tests: the tiny MountainCar run of the training CLI (conftest's `reference_run`), fabricated run folders."""

import csv
import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import tyro

from cnap_jax.cli import TrainArgs, prepare_new_run
from cnap_jax.config import AgentConfig, PPOConfig, TrainConfig
from cnap_jax.runs.run_lock import LOCK_FILE
from cnap_jax.runs.trained import abstract_train_state
from cnap_jax.runs.training_run import train_run
from cnap_jax.training.checkpoints import config_to_json, restore_latest
from cnap_jax.training.loop import Trainer, make_train
from cnap_jax.training.records import TrainState

NUM_UPDATES = 30
# 2 seeds x 30 updates of 2 envs x 16 steps, episodes of 10 steps, a checkpoint every 2 updates.
TINY_ARGS = [
    "--env", "mountaincar", "--seeds", "2", "--total-steps", str(NUM_UPDATES * 32), "--num-envs", "2",
    "--unroll-length", "16", "--minibatches", "2", "--epochs", "1", "--episode-length", "10",
    "--eval-episodes", "5", "--checkpoint-every", "2",
]


@dataclasses.dataclass(frozen=True)
class ReferenceRun:
    """The tiny run, trained uninterrupted through the CLI's training function.

    Attributes:
      run_dir: its run folder.
      trainer: its trainer.
      states: its final train states `[S, ...]` as training left them in memory.
    """

    run_dir: Path
    trainer: Trainer
    states: TrainState


def train_reference_run(out: Path) -> ReferenceRun:
    """Trains the tiny run (`TINY_ARGS`) into `out / "run"`; conftest's `reference_run` does so once per test process."""
    trainer, run_dir, settings = prepare_new_run(tyro.cli(TrainArgs, args=[*TINY_ARGS, "--out", str(out), "--name", "run"]))
    states, _ = train_run(trainer, run_dir, settings)
    return ReferenceRun(run_dir=run_dir, trainer=trainer, states=jax.device_get(states))


def saved_steps(run_dir: Path) -> list[int]:
    """The finished checkpoint steps of a run folder (orbax renames a step into place when it is complete)."""
    directory = run_dir / "checkpoints"
    return sorted(int(path.name) for path in directory.iterdir() if path.name.isdigit()) if directory.exists() else []


def final_state(run_dir: Path):
    return restore_latest(run_dir, abstract_train_state).state


def assert_trees_equal(expected, actual) -> None:
    """Bitwise equality of every leaf, naming the first that differs."""
    expected_leaves = jax.tree_util.tree_leaves_with_path(expected)
    actual_leaves = jax.tree.leaves(actual)
    assert len(expected_leaves) == len(actual_leaves)
    for (path, a), b in zip(expected_leaves, actual_leaves):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape, jax.tree_util.keystr(path)
        assert np.array_equal(a, b, equal_nan=True), f"{jax.tree_util.keystr(path)} differs"


def write_run(run_dir: Path, config: TrainConfig, evaluation: dict, updates: int = 2) -> None:
    """A finished run folder: config, `updates` logged updates per seed (return 10 * seed + update), eval.json."""
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps(config_to_json(config)))
    with (run_dir / "metrics.csv").open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["seed", "update", "train/env_steps", "train/episode_return"])
        for update in range(1, updates + 1):
            for seed in range(config.num_seeds):
                writer.writerow([seed, update, 2048 * update, 10 * seed + update])
    (run_dir / "eval.json").write_text(json.dumps({**evaluation, "device": "test card"}))


def problem_lines(stderr: str) -> list[str]:
    """The errors, warnings and tracebacks in what a command printed to stderr, not its progress lines."""
    lines = stderr.replace("\r", "\n").splitlines()
    return [line for line in lines if line.startswith(("error", "warning", "Traceback", "ERROR", "WARNING"))]


def cnap_config(sampler="manual_gaussian", **agent_changes) -> TrainConfig:
    """A tiny CNAP config on MountainCar: 2 updates of 4 envs x 8 steps, episodes of 6 steps."""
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


def tiny_config(env: str = "mountaincar", **ppo_changes) -> TrainConfig:
    """A tiny PPO config: 2 updates of 4 envs x 8 steps, episodes of 6 steps."""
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


def train_two_seeds(config: TrainConfig):
    """`(trainer, (states, metrics))` of `config` trained for two seeds under `jax.vmap`."""
    trainer = make_train(config)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    return trainer, jax.jit(jax.vmap(trainer.train))(keys)


def folder_snapshot(path):
    """Every file under path with its bytes, but the lock file that a refused process leaves empty."""
    return {
        str(file.relative_to(path)): file.read_bytes()
        for file in sorted(path.rglob("*"))
        if file.is_file() and file.name != LOCK_FILE
    }
