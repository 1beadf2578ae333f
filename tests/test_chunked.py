"""`cnap_jax.training.chunked`: the callbacks of `train_in_chunks` in order, a loop that writes nothing; the NaN guard stops at the update and keeps the last good checkpoint; the first chunk's estimate."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import tyro

from cnap_jax.cli import TrainArgs, config_from_args
from cnap_jax.config import PPOConfig, TrainConfig, preset
from cnap_jax.runs.trained import train_keys
from cnap_jax.runs.training_run import train_run
from cnap_jax.training import chunked
from cnap_jax.training.checkpoints import CheckpointSettings, restore_latest
from cnap_jax.training.chunked import ChunkCallbacks, NonFiniteError, find_non_finite, train_in_chunks
from cnap_jax.training.loop import make_train
from cnap_jax.training.parallel import make_layout, make_mesh
from tiny_runs import TINY_ARGS, saved_steps


def poisoned_from(gradient_step: int) -> optax.GradientTransformation:
    """Turns every parameter update into NaN from the given gradient step (0-based) on."""

    def update(updates, count, params=None):
        scale = jnp.where(count >= gradient_step, jnp.nan, 1.0)
        return jax.tree.map(lambda u: u * scale, updates), count + 1

    return optax.GradientTransformation(lambda params: jnp.zeros((), jnp.int32), update)


@pytest.mark.parametrize(
    "gradient_step, expected",
    [
        # 2 gradient steps per update and 1 update per chunk: step 12 is the first of update 7, so
        # its second minibatch's loss and gradients are NaN; step 13 is its last, so only the
        # parameters are.
        (12, ("non-finite loss/", "loss/total", "loss/grad_norm", "at update 7 (seed 0, 1)")),
        pytest.param(
            13,
            ("non-finite parameters ['params']", "['encoder']['Dense_0']['kernel']", "after update 7 (seed 0, 1)"),
            marks=pytest.mark.slow,  # find_non_finite's unit test covers the message in the default suite.
        ),
    ],
)
def test_nan_guard_stops_at_the_update_and_keeps_the_last_good_checkpoint(tmp_path, gradient_step, expected):
    config = config_from_args(tyro.cli(TrainArgs, args=TINY_ARGS))
    trainer = make_train(config)
    trainer = dataclasses.replace(trainer, optimizer=optax.chain(trainer.optimizer, poisoned_from(gradient_step)))
    run_dir = tmp_path / "run"
    with pytest.raises(NonFiniteError) as error:
        train_run(trainer, run_dir, CheckpointSettings(every=2, keep=3))
    message = str(error.value)
    assert message.startswith(expected[0]) and all(part in message for part in expected[1:]), message
    assert f"The last good checkpoint {run_dir / 'checkpoints' / '6'} is left in place." in message

    assert saved_steps(run_dir) == [2, 4, 6]
    checkpoint = restore_latest(run_dir, lambda config: jax.eval_shape(jax.vmap(trainer.init), train_keys(config)))
    assert checkpoint.step == 6
    assert all(np.isfinite(leaf).all() for leaf in jax.tree.leaves(checkpoint.state.params))
    assert not (run_dir / "eval.json").exists()


def test_find_non_finite_names_parameters_after_the_chunk():
    metrics = {"loss/total": np.ones((2, 3)), "train/episode_return": np.full((2, 3), np.nan)}
    params_finite = {"encoder": {"kernel": np.array([True, False]), "bias": np.array([True, True])}}
    assert find_non_finite(metrics, params_finite, 4) == "non-finite parameters ['encoder']['kernel'] after update 6 (seed 1)"
    metrics["loss/grad_norm"] = np.array([[1.0, np.inf, np.nan], [1.0, 1.0, 1.0]])
    assert find_non_finite(metrics, params_finite, 4) == "non-finite loss/grad_norm at update 5 (seed 0)"
    all_finite = jax.tree.map(lambda leaf: np.ones_like(leaf), params_finite)
    metrics["loss/grad_norm"] = np.ones((2, 3))
    assert find_non_finite(metrics, all_finite, 4) is None


def test_the_first_chunk_says_how_long_training_should_take():
    config = preset("mountaincar", "paper")
    assert chunked._estimate(config, chunk=1, chunk_seconds=2.0, remaining_updates=20) == (
        f"first chunk: 2,498 steps/s; training should take about 40 s on this {jax.devices()[0].device_kind} device"
    )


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
    events.clear()
    assert train_in_chunks(trainer, final, layout, checkpoint_every=2, callbacks=recording_callbacks(events)) == (final, 0.0)
    assert events == [("boundary", 4, False), ("boundary", 4, False)], "a finished run compiles and trains nothing"
    assert capfd.readouterr().err == ""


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
