"""The executor's pre-training configuration (`PretrainConfig`): validation, defaults, where it writes."""

from pathlib import Path

import pytest
import tyro

from cnap_jax.config import ConfigError
from cnap_jax.gnn_executor.imitation import PretrainConfig


def test_pretrain_writes_under_the_working_folder_unless_told_otherwise():
    assert PretrainConfig(graph="binary").out_dir == Path("executors") / "binary"
    assert PretrainConfig(out=Path("elsewhere")).out_dir == Path("elsewhere")


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"hidden": 0}, "hidden"),
        ({"num_states": 1}, "num_states"),
        ({"discount": 1.0}, "discount"),
        ({"edge_probability": 0.0}, "edge_probability"),
        ({"graph": "binary", "num_actions": 3}, "num_actions"),
        ({"input_noise": -1.0}, "input_noise"),
        ({"train_steps": 150, "updates_per_call": 100}, "train_steps"),
    ],
)
def test_invalid_config_names_the_field(overrides, field):
    with pytest.raises(ConfigError, match=rf"^{field} "):
        PretrainConfig(**overrides)


def test_cli_parses_graph_and_defaults_actions():
    config = tyro.cli(PretrainConfig, args=["--graph", "binary", "--train-steps", "200", "--updates-per-call", "100"])
    assert config.graph == "binary" and config.actions == 2 and config.train_steps == 200
    assert tyro.cli(PretrainConfig, args=[]).actions == 8
