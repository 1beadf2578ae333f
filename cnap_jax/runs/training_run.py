"""`train_run`: trains a run into its run folder, evaluates it, and writes the folder's files."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from cnap_jax.envs import make_env
from cnap_jax.failures import close_all, write_atomically
from cnap_jax.progress import phase
from cnap_jax.runs.curves import curves_by_sampler, paper_label, plot_learning_curves
from cnap_jax.runs.episodes import evaluate_seeds, format_summaries, summarize
from cnap_jax.runs.run_folder import eval_keys, train_keys
from cnap_jax.training.checkpoints import FINAL_PARAMS_DIR, Checkpoint, CheckpointSettings, RunCheckpointer, config_to_json
from cnap_jax.training.chunked import train_in_chunks
from cnap_jax.training.loop import Trainer
from cnap_jax.training.metrics_log import RunLogger, read_metrics
from cnap_jax.training.parallel import make_layout, make_mesh
from cnap_jax.training.records import TrainState
from cnap_jax.training.stopping import stop_requests

EVAL_FILE = "eval.json"
"""The final evaluation of a finished run."""
PROCESSES_FILE = "processes.jsonl"
"""A run folder's record of the training processes that trained it, one JSON line each."""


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
    run_dir = Path(run_dir).absolute()
    run_dir.mkdir(parents=True, exist_ok=True)
    if resume is None:
        write_atomically(run_dir / "config.json", json.dumps(config_to_json(config), indent=2))
    with (run_dir / PROCESSES_FILE).open("a") as processes:
        processes.write(json.dumps({
            "resumed_at_update": 0 if resume is None else resume.step, **_machine(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }) + "\n")
    keys = train_keys(config)
    layout = make_layout(trainer, keys, make_mesh(devices), parallel)
    checkpointer = RunCheckpointer(run_dir, config, settings)
    logger = RunLogger(run_dir, config, None if resume is None else resume.step, wandb_project)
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

    write_atomically(
        run_dir / EVAL_FILE,
        json.dumps(
            {**{mode: summarize(r) for mode, r in returns.items()},
             **({"lanes": {sampler: {mode: summarize(r[seeds]) for mode, r in returns.items()} for sampler, seeds in lanes.items()}}
                if lanes else {}),
             "train_seconds": train_seconds, "resumed_at_update": 0 if resume is None else resume.step,
             **_machine()},
            indent=2,
        ),
    )
    metrics = read_metrics(run_dir)
    curves = curves_by_sampler(
        paper_label(config.agent.kind, config.agent.executor),
        metrics["train/env_steps"][0],
        metrics["train/episode_return"],
        lanes,
    )
    plot_learning_curves(curves, run_dir / "learning_curve.png", title=config.env)
    with ocp.StandardCheckpointer() as exporter:
        exporter.save(run_dir / FINAL_PARAMS_DIR, {"params": states.params, "obs_stats": states.obs_stats}, force=True)
    print(f"trained in {train_seconds:.1f} s; run folder: {run_dir}")
    return states, returns


def _machine() -> dict[str, str]:
    """What this process trains with, as eval.json and processes.jsonl record it."""
    return {"jax": jax.__version__, "device": jax.devices()[0].device_kind}
