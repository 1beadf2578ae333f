"""`train_run`: trains a run into its run folder, evaluates it, and writes the folder's files."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from cnap_jax.agents.factory import executor_checksum
from cnap_jax.agents.networks import Params
from cnap_jax.config import TrainConfig
from cnap_jax.envs import make_env
from cnap_jax.failures import close_all
from cnap_jax.progress import PhaseSeconds, phase
from cnap_jax.runs.curves import curves_by_sampler, paper_label, plot_learning_curves
from cnap_jax.runs.episodes import evaluate_seeds, format_summaries
from cnap_jax.runs.folder import RunFolder
from cnap_jax.runs.trained import eval_keys, train_keys
from cnap_jax.training.checkpoints import Checkpoint, CheckpointSettings, RunCheckpointer
from cnap_jax.training.chunked import ChunkCallbacks, ChunkProgress, NonFiniteError, train_in_chunks
from cnap_jax.training.loop import Trainer
from cnap_jax.training.metrics_log import Logger, RunLogger, SilentLogger
from cnap_jax.training.normalization import RunningMeanStd
from cnap_jax.training.parallel import Layout, failing_together, is_writer, local_arrays, make_layout, make_mesh
from cnap_jax.training.records import TrainState
from cnap_jax.training.stopping import StopRequests, stop_if_requested, stop_requests


def train_run(
    trainer: Trainer,
    run_dir: Path,
    settings: CheckpointSettings,
    resume: Checkpoint | None = None,
    wandb_project: str | None = None,
    devices: int = 1,
    parallel: str = "data",
    time_limit: float | None = None,
) -> tuple[TrainState, dict[str, np.ndarray]]:
    """Trains a new run in `run_dir`, or continues `resume`, then evaluates it and writes the run folder.

    Args:
      trainer: the run's trainer.
      run_dir: the run folder; created if missing.
      settings: checkpoint cadence and retention.
      resume: the checkpoint to continue from (of this run folder and configuration).
      wandb_project: also log to this Weights & Biases project.
      devices: devices to train on (0: all).
      parallel: 'data' or 'seeds', see `cnap_jax.training.parallel`.
      time_limit: seconds training may take from here; see `cnap_jax.training.stopping`.

    Returns:
      The final train states of all seeds `[S, ...]`, and the evaluation returns `[S, E]` of
      each mode, "greedy" and "sampled".

    Raises:
      NonFiniteError: the NaN guard stopped training.
      TrainingStopped: SIGTERM, SIGINT or the time limit stopped training after a checkpoint.
    """
    config = trainer.config
    folder = RunFolder(Path(run_dir).absolute())
    resumed_at_update = 0 if resume is None else resume.step
    writer = is_writer()
    with failing_together("to write the run folder"):
        if writer:
            folder.create()
            if resume is None:
                folder.write_config(config)
            folder.record_process(resumed_at_update, executor_checksum(trainer.agent))
    keys = train_keys(config)
    layout = make_layout(trainer, keys, make_mesh(devices), parallel)
    checkpointer = RunCheckpointer(folder.path, config, settings)
    try:
        with failing_together("to open the run's logs"):
            logger = RunLogger(folder.path, config, None if resume is None else resume.step, wandb_project) if writer else SilentLogger()
    except BaseException as error:
        close_all((checkpointer.close,), error)
        raise
    phases = PhaseSeconds()
    record_seconds = (lambda: folder.record_process_seconds(phases),) if writer else ()
    try:
        with stop_requests(time_limit) as stop:
            with phases.timed("initialize"):
                states = _initial_states(trainer, keys, layout, checkpointer, resume)
            with phases.timed("train"):
                states, train_seconds = _train(trainer, states, layout, checkpointer, logger, stop)
        with phases.timed("evaluate"):
            params, obs_stats = local_arrays((states.params, states.obs_stats))
            returns = _evaluate(trainer, params, obs_stats)
        with failing_together("to log the evaluation"):
            logger.log_eval(returns, config.ppo.num_updates)
    except BaseException as error:
        close_all((checkpointer.close, logger.close, *record_seconds), error)
        raise
    with failing_together("to finish the checkpoints and logs"):
        close_all((checkpointer.close, logger.close, *record_seconds))
    folder.export_params(params, obs_stats)  # By every process: orbax's save is a collective, process 0 writes.
    # eval.json last: it marks the run finished, so a failure before it leaves a run that --resume completes.
    if writer:
        _plot_learning_curve(folder, config)
        folder.write_eval(returns, config.seeds_by_sampler(), train_seconds, resumed_at_update)
        print(f"trained in {train_seconds:.1f} s; run folder: {folder.path}")
    return states, returns


def _initial_states(
    trainer: Trainer, keys: jax.Array, layout: Layout, checkpointer: RunCheckpointer, resume: Checkpoint | None
) -> TrainState:
    """The train states of all seeds `[S, ...]` to train from, laid out by `layout`: `resume`'s, or new ones, checkpointed as update 0."""
    if resume is not None:
        return jax.device_put(resume.state, layout.states)
    with phase("compiling and running the initialization"):
        states = jax.block_until_ready(layout.jit_init(trainer)(keys))
    checkpointer.save(states)  # Update 0: CNAP's pre-trained transition model is kept too.
    return states


def _train(
    trainer: Trainer, states: TrainState, layout: Layout, checkpointer: RunCheckpointer, logger: Logger, stop: StopRequests
) -> tuple[TrainState, float]:
    """`train_in_chunks` with the command's callbacks: checkpoints, metrics, a progress bar and stop requests.

    Raises:
      NonFiniteError: the NaN guard stopped training; the message names the last good checkpoint.
      TrainingStopped: `stop` asked training to stop; the states were checkpointed.
    """
    with ChunkProgress(trainer.config) as progress:

        def on_chunk(first_update: int, metrics: dict[str, np.ndarray], seconds: float) -> None:
            progress.report_chunk(first_update, seconds)
            with failing_together("to log the metrics"):
                logger.log_updates(metrics, first_update)

        callbacks = ChunkCallbacks(
            at_boundary=lambda states, next_chunk_seconds: stop_if_requested(stop, next_chunk_seconds, states, checkpointer),
            on_compiled=progress.start,
            on_chunk=on_chunk,
            on_checkpoint=checkpointer.save,
            on_progress=progress.advance,
        )
        try:
            return train_in_chunks(trainer, states, layout, checkpointer.settings.every, callbacks)
        except NonFiniteError as error:
            last_good = checkpointer.latest_step()
            kept = f"checkpoint {checkpointer.step_path(last_good)}" if last_good is not None else "no checkpoint"
            raise NonFiniteError(f"{error}; training stopped. The last good {kept} is left in place.") from error


def _evaluate(trainer: Trainer, params: Params, obs_stats: RunningMeanStd) -> dict[str, np.ndarray]:
    """The final evaluation's returns `[S, E]` of each mode, printed as one summary line each.

    Each process of a multi-host run evaluates the whole, on its own devices.
    """
    config = trainer.config
    eval_env = make_env(config.env, config.eval_episodes, config.episode_length)
    returns = evaluate_seeds(
        trainer.agent, params, obs_stats, eval_keys(config), env=eval_env, config=config, show_progress=True,
    )
    for mode, mode_returns in returns.items():
        print("\n".join(format_summaries(config, mode, mode_returns)))
    return returns


def _plot_learning_curve(folder: RunFolder, config: TrainConfig) -> None:
    """Draws the run's learning curve from its metrics, one curve per sampler lane, to learning_curve.png."""
    metrics = folder.read_metrics()
    if "train/episode_return" not in metrics:  # A log moved aside at the run's last update has no rows.
        print(f"note: {folder.metrics_path} holds no updates; no learning curve is drawn.")
        return
    curves = curves_by_sampler(
        paper_label(config.agent.kind, config.agent.executor),
        metrics["train/env_steps"][0],
        metrics["train/episode_return"],
        config.seeds_by_sampler(),
    )
    plot_learning_curves(curves, folder.learning_curve_path, title=config.env)
