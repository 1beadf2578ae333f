"""Presets, the config's own list of envs, and sampler lanes' seeds."""

import dataclasses
import json

import numpy as np
import pytest

from cnap_jax.config import ENVS, PRESETS, ConfigError, preset
from cnap_jax.runs.trained import train_keys
from cnap_jax.training.checkpoints import config_from_json, config_to_json
from cnap_jax.validation import validate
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


def test_sampler_lanes_split_the_seeds_keep_their_keys_and_survive_config_json():
    config = dataclasses.replace(cnap_config(lane_samplers=("manual_gaussian", "learned_sampling")), num_seeds=2)
    assert {name: list(seeds) for name, seeds in config.seeds_by_sampler().items()} == {"manual_gaussian": [0], "learned_sampling": [1]}
    assert config_from_json(json.loads(json.dumps(config_to_json(config)))) == config  # Tuples survive config.json.
    # Every lane has the keys of a one-sampler run of its seeds.
    one_sampler = dataclasses.replace(config, agent=dataclasses.replace(config.agent, lane_samplers=()), num_seeds=1)
    np.testing.assert_array_equal(train_keys(config), np.tile(train_keys(one_sampler), (2, 1)))
