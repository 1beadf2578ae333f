"""Training in jitted chunks between checkpoints: `train_in_chunks`, with its NaN guard and callbacks, and the command's progress bar."""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

from cnap_jax.config import TrainConfig
from cnap_jax.progress import compile_ahead, format_duration
from cnap_jax.training.loop import Trainer
from cnap_jax.training.parallel import Layout, to_host
from cnap_jax.training.records import TrainState
from cnap_jax.training.seeds import vmap_seeds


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

    return compile_ahead(run_chunk, (states,), f"compiling the training program ({chunk} update(s) per chunk)", "training")


def _estimate(config: TrainConfig, chunk: int, chunk_seconds: float, remaining_updates: int) -> str:
    """The line that follows the first chunk: its speed, and how long the run's training will take at it."""
    steps_per_second = chunk * config.ppo.batch_size / chunk_seconds
    return (
        f"first chunk: {steps_per_second:,.0f} steps/s; training should take about "
        f"{format_duration(chunk_seconds * remaining_updates / chunk)} on this {jax.devices()[0].device_kind} device"
    )


def _ignore(*args: object) -> None:
    """A callback that does nothing."""


@dataclasses.dataclass(frozen=True)
class ChunkCallbacks:
    """What `train_in_chunks` calls as it trains, in the style of brax's `progress_fn`; each does nothing by default."""

    at_boundary: Callable[[TrainState, float], None] = _ignore
    """`(states, next_chunk_seconds)` before compiling, before each chunk and after the last, with the seconds the next chunk is expected to take (0.0 before the first and after the last); what it raises ends training there."""
    on_compiled: Callable[[int, int], None] = _ignore
    """`(start_update, chunk)` once the chunk program is compiled, before the first chunk: the update training starts from and the updates per chunk."""
    on_chunk: Callable[[int, dict[str, np.ndarray], float], None] = _ignore
    """`(first_update, metrics, seconds)` after each chunk, before the NaN guard checks it: its first update (1-based), its metrics `[S, chunk]` and its wall time."""
    on_checkpoint: Callable[[TrainState], None] = _ignore
    """`(states)` every `checkpoint_every` updates and after the last, once the NaN guard has passed the chunk."""
    on_progress: Callable[[int, dict[str, np.ndarray]], None] = _ignore
    """`(last_update, metrics)` after each chunk that the NaN guard passed (and `on_checkpoint`, when due): the update reached and the chunk's metrics."""


def train_in_chunks(
    trainer: Trainer, states: TrainState, layout: Layout, checkpoint_every: int, callbacks: ChunkCallbacks | None = None
) -> tuple[TrainState, float]:
    """Trains all seeds from their current update to the end in jitted chunks, laid out by `layout`.

    The chunks end on every multiple of `checkpoint_every` (see `chunk_size`). After each one
    the NaN guard checks its losses, gradients and parameters for NaN and inf. Logging,
    checkpoints, progress and stop requests are the callers', through `callbacks`.

    Returns:
      The final states and the wall time of the chunks.

    Raises:
      NonFiniteError: a chunk produced a non-finite loss, gradient or parameter; the message
        names the update, the quantities and the seeds, and `on_checkpoint` was not called on it.
      Whatever `callbacks.at_boundary` raises to stop training.
    """
    callbacks = callbacks or ChunkCallbacks()
    num_updates = trainer.config.ppo.num_updates
    start = int(to_host(states.update).flat[0])
    chunk = chunk_size(num_updates, checkpoint_every, start)

    callbacks.at_boundary(states, 0.0)  # Before a compilation that may take minutes.
    if start < num_updates:  # A run resumed after its last update has only its evaluation left: nothing to compile.
        run_chunk = compile_chunk(trainer, states, layout, chunk)
        callbacks.on_compiled(start, chunk)
    elapsed = chunk_seconds = 0.0
    for first in range(start, num_updates, chunk):
        callbacks.at_boundary(states, chunk_seconds)
        chunk_start = time.perf_counter()
        states, metrics, params_finite = run_chunk(states)
        metrics, params_finite = to_host((metrics, params_finite))
        chunk_seconds = time.perf_counter() - chunk_start
        elapsed += chunk_seconds
        callbacks.on_chunk(first + 1, metrics, chunk_seconds)
        problem = find_non_finite(metrics, params_finite, first + 1)
        if problem is not None:
            raise NonFiniteError(problem)
        last = first + chunk
        if last % checkpoint_every == 0 or last == num_updates:
            callbacks.on_checkpoint(states)
        callbacks.on_progress(last, metrics)
    callbacks.at_boundary(states, 0.0)
    return states, elapsed


class ChunkProgress:
    """The command's report of `train_in_chunks`: a progress bar of environment steps and, after the first chunk, an estimate.

    The bar starts once the chunk program is compiled, so that its rate and ETA are those of
    training. Use it as a context manager around training, which closes the bar however
    training ends; `start` is an `on_compiled`, `advance` an `on_progress`, and an `on_chunk`
    calls `report_chunk`.
    """

    def __init__(self, config: TrainConfig):
        self._config = config
        self._bar: tqdm.tqdm | None = None
        self._start = self._chunk = 0

    def __enter__(self) -> ChunkProgress:
        return self

    def __exit__(self, *exception: object) -> None:
        if self._bar is not None:
            self._bar.close()

    def start(self, start_update: int, chunk: int) -> None:
        """`on_compiled`: shows the bar at `start_update`."""
        self._start, self._chunk = start_update, chunk
        batch_size = self._config.ppo.batch_size
        self._bar = tqdm.tqdm(
            total=self._config.ppo.num_updates * batch_size, initial=start_update * batch_size, unit="step", unit_scale=True,
            desc="train",
        )

    def report_chunk(self, first_update: int, seconds: float) -> None:
        """Part of `on_chunk`: after the first chunk, prints its speed and the training time it predicts."""
        if first_update == self._start + 1:
            self._bar.write(_estimate(self._config, self._chunk, seconds, self._config.ppo.num_updates - self._start))

    def advance(self, last_update: int, metrics: dict[str, np.ndarray]) -> None:
        """`on_progress`: moves the bar to `last_update` and shows the chunk's mean episode return."""
        returns = metrics["train/episode_return"]
        self._bar.set_postfix(episode_return=f"{np.nanmean(returns):.2f}" if np.isfinite(returns).any() else "n/a")
        self._bar.update(last_update * self._config.ppo.batch_size - self._bar.n)
