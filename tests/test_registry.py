"""One registry of samplers and one of shipped executors: the config, the network, pretraining, the curves' labels
and the training command's help all read them, and agree with what is shipped."""

import contextlib
import dataclasses
import io
import json
import subprocess
import sys
import typing

import jax
import jax.numpy as jnp
import pytest

from cnap_jax import cli
from cnap_jax.agents.cnap import CNAPNetwork, TreeSpec
from cnap_jax.agents.samplers import SAMPLERS, tree_width
from cnap_jax.config import AgentConfig, ConfigError, TrainConfig
from cnap_jax.executors import SHIPPED_EXECUTORS, pretrain_command
from cnap_jax.gnn_executor.imitation import GraphName, PretrainConfig
from cnap_jax.gnn_executor.storage import MANIFEST_FILE, default_executor_root
from cnap_jax.runs.curves import paper_label
from cnap_jax.validation import validate


def cnap_config(**agent_changes) -> TrainConfig:
    return TrainConfig(agent=AgentConfig(kind="cnap", **agent_changes))


def test_training_command_help_names_every_sampler_and_executor():
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed), pytest.raises(SystemExit):
        cli.main(["--help"])
    help_text = printed.getvalue()
    assert "--sampler" in help_text and "--executor" in help_text
    assert [name for name in list(SAMPLERS) + list(SHIPPED_EXECUTORS) if name not in help_text] == []


@pytest.mark.parametrize("name", SAMPLERS)
def test_config_accepts_every_registered_sampler(name):
    validate(cnap_config(sampler=name))


def test_config_refuses_another_sampler_naming_the_registered_ones():
    with pytest.raises(ConfigError, match=f"^agent.sampler must be one of {', '.join(SAMPLERS)}; got 'no_such_sampler'"):
        validate(cnap_config(sampler="no_such_sampler"))


def test_sampler_lanes_refuse_a_sampler_that_expands_every_action():
    assert [name for name, spec in SAMPLERS.items() if spec.expands_every_action] == ["expand_all"]
    config = dataclasses.replace(cnap_config(lane_samplers=("manual_gaussian", "expand_all")), num_seeds=2)
    with pytest.raises(ConfigError, match="^agent.lane_samplers must be samplers other than expand_all "):
        validate(config)


@pytest.mark.parametrize("name", SAMPLERS)
def test_tree_width_is_the_registered_k_rule(name):
    width = tree_width(AgentConfig(kind="cnap", sampler=name, num_bins=5, num_neighbours=7), action_dim=2)
    assert width == (25 if SAMPLERS[name].expands_every_action else 7)


@pytest.mark.parametrize("name", SAMPLERS)
def test_the_network_holds_exactly_the_registered_layers_of_its_sampler(name):
    spec = SAMPLERS[name]
    tree = TreeSpec(2, 3, spec.tree_width(4, 2, 3), 1, (name,), gumbel_temperature=1.0, gamma=0.9)
    network = CNAPNetwork(tree=tree, hidden_size=4, embedding_size=4, transition_hidden_size=4, executor_hidden_size=4)
    params = jax.eval_shape(network.init, jax.random.PRNGKey(0), jnp.zeros(2), jax.random.PRNGKey(1))["params"]
    shared = {"encoder", "transition", "heads", "node_projection", "edge_projection", "output_projection"}
    assert set(params) - shared == set(spec.layers(2, 3))


def test_config_reads_the_executors_without_importing_jax():
    # The sampler registry imports jax, so config imports it only when validating.
    script = "import sys, cnap_jax.config, cnap_jax.runs.curves; print(sorted({'jax', 'flax'} & set(sys.modules)))"
    assert subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.strip() == "[]"


def test_every_shipped_executor_folder_is_registered_with_its_pretraining():
    folders = sorted(path.name for path in default_executor_root().iterdir() if (path / MANIFEST_FILE).is_file())
    assert folders == sorted(SHIPPED_EXECUTORS)
    assert typing.get_args(GraphName) == tuple(SHIPPED_EXECUTORS)
    for name in SHIPPED_EXECUTORS:
        manifest = json.loads((default_executor_root() / name / MANIFEST_FILE).read_text())
        assert (manifest["graph_type"], manifest["command"]) == (name, pretrain_command(name))
        assert PretrainConfig(graph=name).actions == manifest["num_actions"]
        validate(cnap_config(executor=name))


def test_config_refuses_another_executor_naming_the_shipped_ones():
    with pytest.raises(ConfigError, match=f"^agent.executor must be one of {', '.join(SHIPPED_EXECUTORS)} or"):
        validate(cnap_config(executor="no_such_executor"))


def test_curves_label_runs_by_the_registry():
    labels = {name: paper_label("cnap", name) for name in SHIPPED_EXECUTORS}
    assert labels == {"erdos_renyi": "CNAP-R", "binary": "CNAP-B", "cartpole_tree": "CNAP (cartpole_tree)"}
    assert (paper_label("ppo", "binary"), paper_label("cnap", "/tmp/mine")) == ("PPO", "CNAP (/tmp/mine)")
