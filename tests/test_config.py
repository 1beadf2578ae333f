"""Presets, validation (one sentence naming the field) and the config's own list of envs."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from cnap_jax.agents.factory import make_agent
from cnap_jax.config import ENVS, PRESETS, ConfigError, preset, validate
from cnap_jax.runs.trained import train_keys
from cnap_jax.training.checkpoints import config_from_json, config_to_json
from tiny_runs import cnap_config


@pytest.mark.parametrize("env", ENVS)
@pytest.mark.parametrize("name", PRESETS)
def test_presets_are_valid(env, name):
    validate(preset(env, name))


def test_paper_presets_follow_the_paper():
    mountaincar = preset("mountaincar", "paper")
    assert mountaincar.agent.num_bins == 10
    assert mountaincar.ppo.num_envs == 5 and mountaincar.ppo.num_updates == 20
    assert mountaincar.ppo.num_epochs == 1 and mountaincar.ppo.learning_rate == 1e-3
    humanoid = preset("humanoid", "paper")
    assert humanoid.agent.num_bins == 11
    assert humanoid.ppo.batch_size == 2048 and humanoid.ppo.num_minibatches == 32
    assert humanoid.ppo.total_steps == 1_000_000


def with_ppo(**changes):
    config = preset("mountaincar")
    return dataclasses.replace(config, ppo=dataclasses.replace(config.ppo, **changes))


@pytest.mark.parametrize(
    "config, field",
    [
        (lambda: dataclasses.replace(preset("mountaincar"), agent=dataclasses.replace(preset("mountaincar").agent, num_bins=1)), "agent.num_bins"),
        (lambda: with_ppo(learning_rate=-1e-3), "ppo.learning_rate"),
        (lambda: with_ppo(num_minibatches=7), "ppo.num_minibatches"),
        (lambda: with_ppo(num_minibatches=0), "ppo.num_minibatches"),
        (lambda: with_ppo(total_steps=10), "ppo.total_steps"),
        (lambda: with_ppo(gamma=1.5), "ppo.gamma"),
        (lambda: dataclasses.replace(preset("mountaincar"), env="cartpole"), "env"),
        (lambda: dataclasses.replace(preset("mountaincar"), num_seeds=0), "num_seeds"),
    ],
)
def test_invalid_values_name_the_field(config, field):
    with pytest.raises(ConfigError) as error:
        validate(config())
    message = str(error.value)
    assert message.startswith(field + " ")
    assert message.count(".") >= 1 and "\n" not in message


def test_unknown_preset_and_env():
    with pytest.raises(ConfigError, match="preset must be one of paper, fast"):
        preset("mountaincar", "slow")
    with pytest.raises(ConfigError, match="env must be one of mountaincar"):
        preset("cartpole")


def test_config_knows_every_registered_env():
    # config keeps its own list so that validating a config does not import MuJoCo.
    from cnap_jax.envs import ENV_NAMES

    assert set(ENVS) == set(ENV_NAMES)


def test_authors_preset_is_paper_with_the_authors_code_settings():
    paper, authors = preset("mountaincar", "paper"), preset("mountaincar", "authors")
    assert authors.ppo.learning_rate == 1e-3 and not authors.ppo.anneal_learning_rate
    assert authors.ppo.adam_eps == 1e-8 and authors.ppo.gae_lambda == 1.0
    assert not authors.normalization.observations and not authors.normalization.rewards
    assert authors.agent.policy_head_init == "pytorch"
    assert authors.agent.transition_hidden_size == 16 and authors.agent.pretrain_minibatch_size == 128
    assert dataclasses.replace(authors.ppo, anneal_learning_rate=True, adam_eps=1e-5, gae_lambda=0.95) == paper.ppo
    assert (paper.agent.policy_head_init, paper.agent.planning) == ("orthogonal", "executor")


@pytest.mark.parametrize("field, value", [("policy_head_init", "xavier"), ("planning", "half"), ("tree_precision", "bfloat16")])
def test_bad_ablation_options_are_refused(field, value):
    config = preset("mountaincar")
    with pytest.raises(ConfigError, match=f"agent.{field}"):
        validate(dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="cnap", **{field: value})))


def test_reduced_tree_precision_on_the_cpu_says_it_needs_a_gpu():
    config = preset("mountaincar")
    config = dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="cnap", tree_precision="BF16_BF16_F32"))
    validate(config)
    if jax.default_backend() != "cpu":
        pytest.skip("the check is for CPUs")
    with pytest.raises(ConfigError, match="needs a GPU"):
        make_agent(config, action_dim=1)


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(lane_samplers=("manual_gaussian", "expand_all")), "other than expand_all"),
        (dict(lane_samplers=("manual_gaussian",)), "at least two"),
        (dict(kind="ppo", lane_samplers=("manual_gaussian", "uniform")), "cnap agent"),
        (dict(lane_samplers=("manual_gaussian", "uniform", "reuse_policy")), "multiple of the 3"),
        (dict(lane_samplers=("uniform", "uniform")), "must not repeat"),
    ],
)
def test_bad_sampler_lanes_are_refused(changes, message):
    with pytest.raises(ConfigError, match=message):
        validate(dataclasses.replace(cnap_config(**changes), num_seeds=2))


def test_planning_ablations_need_the_cnap_agent():
    config = cnap_config(planning="zeroed")
    with pytest.raises(ConfigError, match="agent.planning"):
        validate(dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="ppo")))
    with pytest.raises(ConfigError, match="agent.planning"):
        validate(cnap_config(planning="off"))


def test_sampler_lanes_split_the_seeds_keep_their_keys_and_survive_config_json():
    config = dataclasses.replace(cnap_config(lane_samplers=("manual_gaussian", "learned_sampling")), num_seeds=2)
    assert {name: list(seeds) for name, seeds in config.seeds_by_sampler().items()} == {"manual_gaussian": [0], "learned_sampling": [1]}
    assert config_from_json(json.loads(json.dumps(config_to_json(config)))) == config  # Tuples survive config.json.
    # Every lane has the keys of a one-sampler run of its seeds.
    one_sampler = dataclasses.replace(config, agent=dataclasses.replace(config.agent, lane_samplers=()), num_seeds=1)
    np.testing.assert_array_equal(train_keys(config), np.tile(train_keys(one_sampler), (2, 1)))
