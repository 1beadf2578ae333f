"""`metrics.csv` and TensorBoard hold every metric per seed; a resumed logger drops what came after its checkpoint; W&B is optional."""

import builtins
import dataclasses
import json
import struct
from collections import defaultdict

import jax
import numpy as np
import pytest
from tensorboardX.proto import event_pb2

from cnap_jax.agents import factory
from cnap_jax.config import AgentConfig, PPOConfig, TrainConfig, preset
from cnap_jax.gnn_executor.processor import init_executor, processor_params_of
from cnap_jax.runs.training_run import train_run
from cnap_jax.training import loop
from cnap_jax.training.checkpoints import CheckpointSettings
from cnap_jax.training.metrics_log import MetricsLogDamaged, RunLogger, read_metrics
from tiny_runs import NUM_UPDATES


def read_scalars(folder) -> dict[str, dict[int, float]]:
    """tag -> {step: value} of the TensorBoard event files in a folder (TFRecord: length, crc, event, crc)."""
    scalars = defaultdict(dict)
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data, offset = path.read_bytes(), 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset : offset + 8])
            event = event_pb2.Event.FromString(data[offset + 12 : offset + 12 + length])
            offset += 12 + length + 4
            for value in event.summary.value:
                scalars[value.tag][event.step] = value.simple_value
    return scalars


def test_tensorboard_and_csv_hold_every_metric_per_seed(reference_run):
    reference = reference_run
    metrics = read_metrics(reference.run_dir)
    np.testing.assert_array_equal(metrics["update"], np.arange(1, NUM_UPDATES + 1))
    assert metrics["loss/total"].shape == (2, NUM_UPDATES)
    batch = reference.trainer.config.ppo.batch_size
    for seed in (0, 1):
        scalars = read_scalars(reference.run_dir / "tensorboard" / f"seed_{seed}")
        for name in ("loss/total", "loss/grad_norm", "loss/approx_kl", "train/episode_return", "train/episodes"):
            assert sorted(scalars[name]) == [update * batch for update in range(1, NUM_UPDATES + 1)], name
            np.testing.assert_allclose([scalars[name][u * batch] for u in range(1, NUM_UPDATES + 1)], metrics[name][seed], rtol=1e-6)
        assert set(scalars) >= {"eval/greedy_return", "eval/sampled_return", "eval/greedy_return_std"}
        assert list(scalars["eval/greedy_return"]) == [NUM_UPDATES * batch]


def test_resumed_logger_drops_what_came_after_the_checkpoint(tmp_path):
    config = preset("mountaincar")
    chunk = lambda value: {"loss/total": np.full((1, 2), value), "train/env_steps": np.ones((1, 2))}  # noqa: E731
    logger = RunLogger(tmp_path, config)
    logger.log_updates(chunk(1.0), first_update=1)
    logger.log_updates(chunk(2.0), first_update=3)
    logger.close()
    with (tmp_path / "metrics.csv").open("a") as file:
        file.write("0,5,3.0")  # A row cut off by a kill.
    logger = RunLogger(tmp_path, config, resumed_from=2)
    logger.log_updates(chunk(4.0), first_update=3)
    logger.close()
    metrics = read_metrics(tmp_path)
    np.testing.assert_array_equal(metrics["update"], [1, 2, 3, 4])
    np.testing.assert_array_equal(metrics["loss/total"], [[1.0, 1.0, 4.0, 4.0]])
    assert not (tmp_path / "wandb").exists()


@pytest.mark.parametrize(
    "damage, what",
    [
        (lambda text: text.replace("seed,update", "seed,updat", 1), "its first line is not a header that begins with seed,update"),
        (lambda text: text.replace("\n0,2,", "\n0,x,", 1), "line 3 has no update number"),
        (lambda text: text.replace("loss/total", "loss/totl", 1), "its header's columns are not this run's metrics"),
        (lambda text: text.replace("\n0,1,", "\n0,1,x", 1), "line 2 is not one number per column of its header"),
        (lambda text: text.replace("\n0,2,", "\n0,2,,", 1), "line 3 is not one number per column of its header"),
    ],
    ids=["header", "row", "columns", "value", "row-length"],
)
def test_a_damaged_log_is_refused_on_resume_and_left_as_it_was(tmp_path, damage, what):
    config = preset("mountaincar")
    chunk = {"loss/total": np.ones((1, 2)), "train/env_steps": np.ones((1, 2))}
    logger = RunLogger(tmp_path, config)
    logger.log_updates(chunk, first_update=1)
    logger.log_updates(chunk, first_update=3)
    logger.close()
    path = tmp_path / "metrics.csv"
    path.write_text(damage(path.read_text()))
    damaged = path.read_text()
    with pytest.raises(MetricsLogDamaged) as error:
        RunLogger(tmp_path, config, resumed_from=2).log_updates(chunk, first_update=3)
    assert str(error.value) == f"{path} is damaged ({what}); move it aside and resume again, which logs the updates after 2 to a new one."
    if what.startswith(("its first", "line")):
        assert path.read_text() == damaged, "refused before it was changed"


def test_wandb_is_optional(tmp_path, monkeypatch):
    real_import = builtins.__import__

    def without_wandb(name, *args, **kwargs):
        if name == "wandb":
            raise ImportError("No module named 'wandb'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", without_wandb)
    with pytest.raises(RuntimeError, match="pip install wandb"):
        RunLogger(tmp_path, preset("mountaincar"), wandb_project="cnap_jax")


@pytest.mark.slow  # ~20 s of compiling; test_cnap checks these metrics exist in the loop.
def test_cnap_metrics_reach_tensorboard_and_csv(tmp_path, monkeypatch):
    # An untrained executor stands in for the shipped one: the metrics, not the planning, are tested.
    untrained = (processor_params_of(init_executor(jax.random.PRNGKey(0), 8)), {"hidden": 8})
    monkeypatch.setattr(factory, "load_executor", lambda name, root=None: untrained)
    config = TrainConfig(
        env="mountaincar",
        episode_length=6,
        agent=AgentConfig(kind="cnap", num_bins=3, hidden_size=4, embedding_size=4, transition_hidden_size=4, sampler="expand_all"),
        ppo=PPOConfig(total_steps=2 * 2 * 8, num_envs=2, unroll_length=8, num_epochs=1, num_minibatches=2),
        eval_episodes=2,
    )
    train_run(loop.make_train(config), tmp_path / "run", CheckpointSettings(every=1, keep=1))
    cnap_keys = {"loss/transition_pos", "loss/transition_neg", "train/sampler_distinct_fraction", "train/tree_child_distance"}
    assert cnap_keys <= set(read_metrics(tmp_path / "run"))
    scalars = read_scalars(tmp_path / "run" / "tensorboard" / "seed_0")
    assert all(sorted(scalars[key]) == [16, 32] for key in cnap_keys)
    # JSON has lists, not tuples (agent.lane_samplers).
    assert json.loads(json.dumps(dataclasses.asdict(config))) == json.loads((tmp_path / "run" / "config.json").read_text())
