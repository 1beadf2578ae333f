"""`train_run`: trains a run into its run folder, evaluates it, and writes the folder's files."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from cnap_jax.envs import make_env
from cnap_jax.failures import close_all
from cnap_jax.progress import phase
from cnap_jax.runs.curves import curves_by_sampler, paper_label, plot_learning_curves
from cnap_jax.runs.episodes import evaluate_seeds, format_summaries
from cnap_jax.runs.folder import RunFolder
from cnap_jax.runs.run_folder import eval_keys, train_keys
from cnap_jax.training.checkpoints import Checkpoint, CheckpointSettings, RunCheckpointer
from cnap_jax.training.chunked import train_in_chunks
from cnap_jax.training.loop import Trainer
from cnap_jax.training.metrics_log import RunLogger
from cnap_jax.training.parallel import make_layout, make_mesh
from cnap_jax.training.records import TrainState
from cnap_jax.training.stopping import stop_requests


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
    lanes = config.seeds_by_sampler()  # Reported apart.
    folder = RunFolder(Path(run_dir).absolute())
    resumed_at_update = 0 if resume is None else resume.step
    folder.create()
    if resume is None:
        folder.write_config(config)
    folder.record_process(resumed_at_update)
    keys = train_keys(config)
    layout = make_layout(trainer, keys, make_mesh(devices), parallel)
    checkpointer = RunCheckpointer(folder.path, config, settings)
    logger = RunLogger(folder.path, config, None if resume is None else resume.step, wandb_project)
    try:
        with stop_requests(time_limit) as stop:
            if resume is None:
                init = jax.jit(trainer.init_seeds, in_shardings=layout.per_seed, out_shardings=layout.states)
                with phase("compiling and running the initialization"):
                    states = jax.block_until_ready(init(keys))
                checkpointer.save(states)  # Update 0: CNAP's pre-trained transition model is kept too.
            else:
                states = jax.device_put(resume.state, layout.states)
            states, train_seconds = train_in_chunks(trainer, states, checkpointer, logger, layout, stop)

        eval_env = make_env(config.env, config.eval_episodes, config.episode_length)
        returns = evaluate_seeds(
            trainer.agent, states.params, states.obs_stats, eval_keys(config), env=eval_env, config=config,
            show_progress=True,
        )
        for mode, mode_returns in returns.items():
            print("\n".join(format_summaries(config, mode, mode_returns)))
        logger.log_eval(returns, config.ppo.num_updates)
    except BaseException as error:
        close_all((checkpointer.close, logger.close), error)
        raise
    close_all((checkpointer.close, logger.close))

    folder.write_eval(returns, lanes, train_seconds, resumed_at_update)
    metrics = folder.read_metrics()
    curves = curves_by_sampler(
        paper_label(config.agent.kind, config.agent.executor),
        metrics["train/env_steps"][0],
        metrics["train/episode_return"],
        lanes,
    )
    plot_learning_curves(curves, folder.learning_curve_path, title=config.env)
    folder.export_params(states.params, states.obs_stats)
    print(f"trained in {train_seconds:.1f} s; run folder: {folder.path}")
    return states, returns
