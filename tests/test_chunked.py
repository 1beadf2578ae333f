"""`cnap_jax.training.chunked.train_in_chunks`: its callbacks, in order, and a loop that writes nothing and prints only its compilation."""

import dataclasses

import jax
import jax.numpy as jnp
import optax
import pytest

from cnap_jax.config import PPOConfig, TrainConfig
from cnap_jax.runs.run_folder import train_keys
from cnap_jax.training.chunked import ChunkCallbacks, NonFiniteError, train_in_chunks
from cnap_jax.training.loop import make_train
from cnap_jax.training.parallel import make_layout, make_mesh

# 4 updates of 2 envs x 8 steps: chunks of 1 update, a checkpoint every 2.
CONFIG = TrainConfig(
    env="mountaincar", episode_length=6, eval_episodes=1,
    ppo=PPOConfig(total_steps=4 * 2 * 8, num_envs=2, unroll_length=8, num_epochs=1, num_minibatches=2),
)


def initial_states(trainer):
    keys = train_keys(trainer.config)
    layout = make_layout(trainer, keys, make_mesh(1), "data")
    return jax.jit(trainer.init_seeds)(keys), layout


def recording_callbacks(events: list) -> ChunkCallbacks:
    """Callbacks that append what they are called with to `events`."""
    update = lambda states: int(states.update[0])  # noqa: E731
    return ChunkCallbacks(
        at_boundary=lambda states, seconds: events.append(("boundary", update(states), seconds > 0)),
        on_compiled=lambda start, chunk: events.append(("compiled", start, chunk)),
        on_chunk=lambda first, metrics, seconds: events.append(("chunk", first, metrics["loss/total"].shape)),
        on_checkpoint=lambda states: events.append(("checkpoint", update(states))),
        on_progress=lambda last, metrics: events.append(("progress", last)),
    )


def test_callbacks_come_in_order_and_the_loop_writes_nothing(tmp_path, monkeypatch, capfd):
    monkeypatch.chdir(tmp_path)
    trainer = make_train(CONFIG)
    states, layout = initial_states(trainer)
    events = []
    capfd.readouterr()
    final, seconds = train_in_chunks(trainer, states, layout, checkpoint_every=2, callbacks=recording_callbacks(events))
    assert int(final.update[0]) == 4 and seconds > 0
    per_update = lambda u: [("boundary", u - 1, u > 1), ("chunk", u, (1, 1))] + [("checkpoint", u)] * (u % 2 == 0) + [("progress", u)]  # noqa: E731
    assert events == [("boundary", 0, False), ("compiled", 0, 1), *sum((per_update(u) for u in range(1, 5)), []), ("boundary", 4, False)]
    assert list(tmp_path.iterdir()) == []
    printed = capfd.readouterr()
    assert printed.out == "" and printed.err.startswith("compiling the training program (1 update(s) per chunk)..."), "only the compilation's phase"
    assert printed.err.count("\n") == 2


def test_what_at_boundary_raises_ends_training_there():
    trainer = make_train(CONFIG)
    states, layout = initial_states(trainer)
    progressed = []

    def stop_after_two(states, seconds):
        if int(states.update[0]) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_in_chunks(trainer, states, layout, 2, ChunkCallbacks(at_boundary=stop_after_two, on_progress=lambda last, _: progressed.append(last)))
    assert progressed == [1, 2]


def test_a_non_finite_chunk_is_reported_but_neither_checkpointed_nor_counted_as_progress():
    trainer = make_train(CONFIG)
    poisoned = optax.GradientTransformation(lambda params: (), lambda updates, state, params=None: (jax.tree.map(lambda u: u * jnp.nan, updates), state))
    trainer = dataclasses.replace(trainer, optimizer=optax.chain(trainer.optimizer, poisoned))
    states, layout = initial_states(trainer)
    events = []
    with pytest.raises(NonFiniteError) as error:
        train_in_chunks(trainer, states, layout, 1, recording_callbacks(events))
    message = str(error.value)
    assert message.startswith("non-finite loss/") and message.endswith(" at update 1 (seed 0)"), "the checkpoint sentence is the caller's"
    assert events[-1] == ("chunk", 1, (1, 1)), "the chunk was reported, then nothing else"
