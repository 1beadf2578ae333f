"""Trained runs: their seeds' keys, the shape of their train state, and loading a run folder's policy back.

`load_policy(run_dir)` restores the newest good checkpoint of a run folder written by
`python -m cnap_jax.train` and returns its policy as one jitted function:

    policy = load_policy("runs/mountaincar-ppo-20270101-120000")
    actions = policy(obs, jax.random.PRNGKey(0))  # obs [O] or [B, O] -> actions [D] or [B, D]
"""

from __future__ import annotations

import dataclasses
import functools
import stat
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from cnap_jax.agents.factory import executor_checksum, executor_folder
from cnap_jax.config import TrainConfig
from cnap_jax.envs import make_env
from cnap_jax.failures import first_line
from cnap_jax.runs.episodes import act_on_raw_obs, record_episode
from cnap_jax.runs.folder import RunFolder, read_run_file
from cnap_jax.training.checkpoints import CheckpointError, NoUsableCheckpoint, restore_latest
from cnap_jax.training.loop import Trainer, make_train
from cnap_jax.training.records import TrainState


def _seed_keys(config: TrainConfig, stream: int) -> jax.Array:
    """`[S, 2]` keys of one stream of the base seed; with sampler lanes every lane gets the same keys.

    Those are the keys of a run of the lane's seeds alone: a lane reproduces the separate run
    of its sampler, and lane i's seed j shares its key with seed j of the PPO run.
    """
    num_lanes = len(config.agent.samplers)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(config.seed), stream), config.num_seeds // num_lanes)
    return jnp.tile(keys, (num_lanes, 1))


def train_keys(config: TrainConfig) -> jax.Array:
    """`[S, 2]` keys of the training seeds."""
    return _seed_keys(config, 0)


def eval_keys(config: TrainConfig) -> jax.Array:
    """`[S, 2]` keys of the final evaluation, disjoint from the training keys."""
    return _seed_keys(config, 1)


def trainer_for(config: TrainConfig) -> Trainer:
    """`make_train(config)`, built once per configuration and state of its executor's files (a CNAP agent loads its executor).

    An executor pretrained again into the same folder is loaded again, so that a notebook or
    script that trains, pretrains with `--replace` and checks a run in one process sees it.
    """
    return _cached_trainer(config, _executor_files(config))


@functools.lru_cache(maxsize=8)
def _cached_trainer(config: TrainConfig, executor_files: tuple) -> Trainer:
    del executor_files  # Part of the cache's key only.
    return make_train(config)


def _executor_files(config: TrainConfig) -> tuple:
    """Path, size and modification time of each file in a CNAP config's executor folder; () for PPO."""
    if config.agent.kind != "cnap":
        return ()
    stamps = []
    for path in sorted(executor_folder(config.agent.executor).rglob("*")):
        try:
            status = path.stat()
        except FileNotFoundError:  # Removed since it was listed: loading the executor tells.
            continue
        if stat.S_ISREG(status.st_mode):
            stamps.append((str(path), status.st_size, status.st_mtime_ns))
    return tuple(stamps)


def abstract_train_state(config: TrainConfig) -> TrainState:
    """The shapes and dtypes of the train state of all seeds `[S, ...]`, without computing it."""
    return jax.eval_shape(trainer_for(config).init_seeds, train_keys(config))


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """A run folder's configuration and trained policy: of its newest good checkpoint, or of `params/`."""

    run_dir: Path
    """The run folder."""
    trainer: Trainer
    """The run's trainer (its agent, environment and configuration)."""
    params: Any
    """The agent parameters of all seeds, host arrays `[S, ...]`."""
    obs_stats: Any
    """The observation statistics of all seeds `[S, ...]`."""
    step: int
    """The update the parameters were saved after."""

    @property
    def config(self) -> TrainConfig:
        return self.trainer.config


def _read_or_refuse(path: Path, read: Callable[[], Any]) -> Any:
    """`read()` of the run file `path`, or a CheckpointError that names the file and why it does not read."""
    try:
        return read_run_file(path, read)
    except ValueError as error:
        raise CheckpointError(str(error)) from error


def _run_config(folder: RunFolder) -> TrainConfig:
    """The run's config.json, or a CheckpointError that says why it does not read."""
    return _read_or_refuse(folder.config_path, folder.read_config)


def _load_final_params(folder: RunFolder) -> TrainedRun:
    """The run from its `params/` and `config.json`, which a finished run keeps when `checkpoints/` is gone."""
    config = _run_config(folder)
    abstract = abstract_train_state(config)
    params, obs_stats = _read_or_refuse(folder.params_path, lambda: folder.read_params(abstract.params, abstract.obs_stats))
    return TrainedRun(folder.path, trainer_for(config), params, obs_stats, config.ppo.num_updates)


def check_executor_unchanged(folder: RunFolder) -> None:
    """Raises CheckpointError if a CNAP run's executor folder no longer holds the executor it trained with.

    Runs name their executor by its folder (or a shipped one's name), whose contents can change
    after the run: pretrained again with `--replace`, or shipped anew with another version of the
    package. The checksum the run's first process recorded tells; checked before the run's
    checkpoints are read, whose shapes follow the executor's width. Runs from before it was
    recorded, and agents without an executor, pass.

    Raises:
      CheckpointError: the checksums differ.
      ExecutorLoadError: the executor folder is missing or corrupt.
    """
    recorded = folder.trained_executor_sha256()
    if recorded is None:
        return
    config = _run_config(folder)
    now = executor_checksum(trainer_for(config).agent)
    if now != recorded:
        raise CheckpointError(
            f"{folder.path} was trained with another executor than its config's ({config.agent.executor}) holds now "
            f"(checksum {recorded[:12]}..., now {str(now)[:12]}...); put that executor back to evaluate or resume it."
        )


def load_run(run_dir: Path | str) -> TrainedRun:
    """Restores the newest good checkpoint of a run folder, or its final `params/` without `checkpoints/`, without a usable one,
    or where a finished run's last checkpoint is unusable.

    Newer checkpoints that were unusable are warned about; one that a live run's rotation
    removes while it is read is passed over silently (see `restore_latest`).

    Raises:
      CheckpointError: the folder has no usable checkpoint, and no `params/` of a finished run; or
        the run trained with another executor than its executor folder holds now.
      ExecutorLoadError: the run's executor folder is missing or corrupt.
    """
    run_dir = Path(run_dir)
    folder = RunFolder(run_dir)
    check_executor_unchanged(folder)
    if not folder.checkpoints_path.is_dir() and folder.params_path.is_dir():
        return _load_final_params(folder)
    # A finished run's params/ are its last update's: nothing is lost without its checkpoints, and
    # they are newer than a checkpoint left behind a rejected one.
    finished = folder.is_evaluated() and folder.params_path.is_dir()
    try:
        checkpoint = restore_latest(run_dir, abstract_train_state)
    except CheckpointError as error:
        if not finished:
            raise
        reasons = error.reasons if isinstance(error, NoUsableCheckpoint) else first_line(error)
        warnings.warn(f"{run_dir}: no checkpoint is usable ({reasons}); using its final params/.", stacklevel=2)
        return _load_final_params(folder)
    use_final = finished and checkpoint.step < checkpoint.config.ppo.num_updates
    for step, reason in checkpoint.rejected:
        using = "its final params/" if use_final else str(checkpoint.step)
        warnings.warn(f"{run_dir}: checkpoint {step} is unusable ({reason}); using {using}.", stacklevel=2)
    if use_final:
        return _load_final_params(folder)
    state = checkpoint.state
    return TrainedRun(run_dir, trainer_for(checkpoint.config), state.params, state.obs_stats, checkpoint.step)


def record_seed_episode(run: TrainedRun, greedy: bool, seed_index: int = 0) -> tuple[Any, float]:
    """`episodes.record_episode` for one seed of the run (default: the first), with its evaluation key."""
    config = run.config
    params, obs_stats = jax.tree.map(lambda leaf: leaf[seed_index], (run.params, run.obs_stats))
    return record_episode(
        run.trainer.agent, params, obs_stats, eval_keys(config)[seed_index], env=make_env(config.env, 1, config.episode_length),
        config=config, greedy=greedy,
    )


def load_policy(run_dir: Path | str, seed_index: int = 0, greedy: bool = True) -> Callable[[Any, jax.Array], jax.Array]:
    """The trained policy of one seed of a run folder, jitted.

    Args:
      run_dir: a run folder written by `python -m cnap_jax.train`.
      seed_index: which of the run's seeds.
      greedy: act with each dimension's most likely bin; False samples from the policy.

    Returns:
      `policy_fn(obs, key)`: raw observations `[O]` or `[B, O]` (normalized inside with the
      run's statistics) to continuous actions `[D]` or `[B, D]`. `key` drives sampling and
      CNAP's planning tree.
    """
    run = load_run(run_dir)
    if not 0 <= seed_index < run.config.num_seeds:
        raise ValueError(f"seed_index must lie in [0, {run.config.num_seeds}); got {seed_index}.")
    params, obs_stats = jax.tree.map(lambda leaf: leaf[seed_index], (run.params, run.obs_stats))
    env = run.trainer.env
    config = run.config

    observation_size = obs_stats.mean.shape[-1]

    @jax.jit
    def act(batch: jax.Array, key: jax.Array) -> jax.Array:
        return act_on_raw_obs(run.trainer.agent, params, obs_stats, batch, key, env=env, config=config, greedy=greedy)

    def policy_fn(obs: Any, key: jax.Array) -> jax.Array:
        obs = jnp.asarray(obs, jnp.float32)  # A list or a NumPy array of an env outside JAX, too.
        if obs.ndim not in (1, 2) or obs.shape[-1] != observation_size:
            raise ValueError(f"obs must be [{observation_size}] or [B, {observation_size}] ({config.env}'s observations); got shape {obs.shape}.")
        actions = act(obs if obs.ndim == 2 else obs[None], key)
        return actions if obs.ndim == 2 else actions[0]

    return policy_fn

