"""Training in jitted chunks between checkpoints: `train_in_chunks`, with its NaN guard and progress bar."""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from cnap_jax.config import TrainConfig
from cnap_jax.progress import format_duration, phase
from cnap_jax.training.checkpoints import RunCheckpointer
from cnap_jax.training.loop import Trainer
from cnap_jax.training.metrics_log import RunLogger
from cnap_jax.training.parallel import Layout
from cnap_jax.training.records import TrainState
from cnap_jax.training.seeds import vmap_seeds
from cnap_jax.training.stopping import StopRequests, stop_if_requested


class NonFiniteError(RuntimeError):
    """A loss, gradient or parameter became NaN or infinite; the message names the update and the quantity."""


def chunk_size(num_updates: int, checkpoint_every: int | None = None, start: int = 0, target_chunks: int = 20) -> int:
    """Updates per jitted chunk: the largest that gives about `target_chunks` reports and ends on every checkpoint.

    It divides `num_updates`, `checkpoint_every` and the update `start` a resumed run
    continues from, so that every chunk has the same length and one compilation serves all.
    """
    wanted = max(1, num_updates // target_chunks)
    common = math.gcd(num_updates, checkpoint_every or 0, start)
    return max(d for d in range(1, wanted + 1) if common % d == 0)


def find_non_finite(metrics: dict[str, np.ndarray], params_finite: object, first_update: int) -> str | None:
    """Names the first non-finite loss term, gradient norm or parameter of a chunk, if any.

    Args:
      metrics: name -> `[S, C]` values of the chunk's updates; `loss/...` entries are
        checked (`loss/grad_norm` is the gradients' global norm). `train/episode_return` is
        NaN by design when no episode ended, so `train/...` is not.
      params_finite: the parameter tree with one bool `[S]` per leaf: all its values finite.
      first_update: the update number of the chunk's first column.

    Returns:
      A sentence naming the update, the quantities and the seeds; None if all is finite.
    """
    loss_names = sorted(name for name in metrics if name.startswith("loss/"))
    num_updates = metrics[loss_names[0]].shape[1]
    for offset in range(num_updates):
        bad = {name: np.flatnonzero(~np.isfinite(metrics[name][:, offset])) for name in loss_names}
        bad = {name: seeds for name, seeds in bad.items() if seeds.size}
        if bad:
            seeds = sorted(set(np.concatenate(list(bad.values())).tolist()))
            return f"non-finite {', '.join(bad)} at update {first_update + offset} (seed {', '.join(map(str, seeds))})"
    bad_leaves = [
        (jax.tree_util.keystr(path), np.flatnonzero(~finite))
        for path, finite in jax.tree_util.tree_leaves_with_path(params_finite)
        if not finite.all()
    ]
    if bad_leaves:
        names = ", ".join(path for path, _ in bad_leaves)
        seeds = sorted(set(np.concatenate([seeds for _, seeds in bad_leaves]).tolist()))
        last_update = first_update + num_updates - 1
        return f"non-finite parameters {names} after update {last_update} (seed {', '.join(map(str, seeds))})"
    return None


def compile_chunk(trainer: Trainer, states: TrainState, layout: Layout, chunk: int) -> Callable:
    """The program that trains all seeds `states` by `chunk` updates, compiled ahead for them.

    It returns the new states, the chunk's metrics `[S, chunk]` and, per parameter leaf, a
    bool `[S]`: all its values are finite. Compiling it apart lets the progress bar start
    after compilation, so that its rate and ETA are those of training.
    """

    @functools.partial(
        jax.jit, in_shardings=(layout.states,), out_shardings=(layout.states, layout.per_seed, layout.per_seed)
    )
    def run_chunk(states: TrainState) -> tuple[TrainState, dict, object]:
        states, metrics = vmap_seeds(lambda state: trainer.run(state, chunk))(states)
        # One bool per seed and leaf, fetched with the metrics: no extra transfer inside the loop.
        params_finite = jax.tree.map(
            lambda leaf: jnp.isfinite(leaf).reshape(leaf.shape[0], -1).all(axis=1), states.params
        )
        return states, metrics, params_finite

    with phase(f"compiling the training program ({chunk} update(s) per chunk)"):
        return run_chunk.lower(states).compile()


def _estimate(config: TrainConfig, chunk: int, chunk_seconds: float, remaining_updates: int) -> str:
    """The line that follows the first chunk: its speed, and how long the run's training will take at it."""
    steps_per_second = chunk * config.ppo.batch_size / chunk_seconds
    return (
        f"first chunk: {steps_per_second:,.0f} steps/s; training should take about "
        f"{format_duration(chunk_seconds * remaining_updates / chunk)} on this {jax.devices()[0].device_kind} device"
    )


def train_in_chunks(
    trainer: Trainer,
    states: TrainState,
    checkpointer: RunCheckpointer,
    logger: RunLogger,
    layout: Layout,
    stop: StopRequests | None = None,
) -> tuple[TrainState, float]:
    """Trains all seeds from their current update to the end in jitted chunks, laid out by `layout`.

    Between chunks it logs the chunk's metrics, checks losses, gradients and parameters
    for NaN and inf, reports return and steps/s, and checkpoints every
    `checkpointer.settings.every` updates and after the last. Before compiling, before each
    chunk and after the last, it stops if `stop` asks it to (see `stop_if_requested`).

    Returns:
      The final states and the wall time of the chunks.

    Raises:
      NonFiniteError: a chunk produced a non-finite loss, gradient or parameter; nothing of
        it was checkpointed.
      TrainingStopped: `stop` asked training to stop; the states were checkpointed.
    """
    stop = stop or StopRequests()
    config = trainer.config
    num_updates = config.ppo.num_updates
    start = int(np.asarray(states.update).flat[0])
    every = checkpointer.settings.every
    chunk = chunk_size(num_updates, every, start)

    stop_if_requested(stop, 0.0, states, checkpointer)  # Before a compilation that may take minutes.
    run_chunk = compile_chunk(trainer, states, layout, chunk)
    elapsed = chunk_seconds = 0.0
    bar = tqdm.tqdm(
        total=num_updates * config.ppo.batch_size,
        initial=start * config.ppo.batch_size,
        unit="step",
        unit_scale=True,
        desc="train",
    )
    with bar:
        for first in range(start, num_updates, chunk):
            stop_if_requested(stop, chunk_seconds, states, checkpointer)
            chunk_start = time.perf_counter()
            states, metrics, params_finite = run_chunk(states)
            metrics, params_finite = jax.device_get((metrics, params_finite))
            chunk_seconds = time.perf_counter() - chunk_start
            elapsed += chunk_seconds
            if first == start:
                bar.write(_estimate(config, chunk, chunk_seconds, num_updates - start))
            logger.log_updates(metrics, first + 1)
            problem = find_non_finite(metrics, params_finite, first + 1)
            if problem is not None:
                last_good = checkpointer.latest_step()
                kept = f"checkpoint {checkpointer.step_path(last_good)}" if last_good is not None else "no checkpoint"
                raise NonFiniteError(f"{problem}; training stopped. The last good {kept} is left in place.")
            last = first + chunk
            if last % every == 0 or last == num_updates:
                checkpointer.save(states)
            returns = metrics["train/episode_return"]
            bar.set_postfix(episode_return=f"{np.nanmean(returns):.2f}" if np.isfinite(returns).any() else "n/a")
            bar.update(chunk * config.ppo.batch_size)
    stop_if_requested(stop, 0.0, states, checkpointer)
    return states, elapsed
