"""`validate`: a bad value stops with one sentence naming its field, before anything is compiled."""

import dataclasses

import jax
import pytest

from cnap_jax.agents import samplers
from cnap_jax.agents.factory import make_agent
from cnap_jax.config import ConfigError, preset
from cnap_jax.validation import validate
from tiny_runs import cnap_config


def with_agent(**changes):
    config = preset("mountaincar")
    return dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="cnap", **changes))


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
        (lambda: dataclasses.replace(preset("mountaincar"), seed=2**31), "seed"),
        *[(lambda change=change: with_agent(**change), "agent." + next(iter(change))) for change in (
            {"transition_hidden_size": 0}, {"pretrain_epochs": -1}, {"transition_hinge": float("nan")},
            {"transition_sigma": float("inf")}, {"gumbel_temperature": 0.0}, {"expand_all_limit": -5})],
    ],
)
def test_invalid_values_name_the_field(config, field):
    with pytest.raises(ConfigError) as error:
        validate(config())
    message = str(error.value)
    assert message.startswith(field + " ")
    assert message.count(".") >= 1 and "\n" not in message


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


def test_lane_samplers_that_share_a_layer_are_refused(monkeypatch):
    learned = samplers.SAMPLERS["learned_sampling"]
    # A sampler of one's own that reuses learned sampling's layer, and so its parameter name.
    monkeypatch.setitem(samplers.SAMPLERS, "greedy_learned", dataclasses.replace(learned, summary="the top-K bins of learned logits"))
    with pytest.raises(ConfigError, match=r"agent.lane_samplers \('learned_sampling', 'greedy_learned'\) share the layers sampler_logits; "):
        validate(dataclasses.replace(cnap_config(lane_samplers=("learned_sampling", "greedy_learned")), num_seeds=2))
    validate(dataclasses.replace(cnap_config(lane_samplers=("learned_sampling", "learned_gaussian")), num_seeds=2))


def test_planning_ablations_need_the_cnap_agent():
    config = cnap_config(planning="zeroed")
    with pytest.raises(ConfigError, match="agent.planning"):
        validate(dataclasses.replace(config, agent=dataclasses.replace(config.agent, kind="ppo")))
    with pytest.raises(ConfigError, match="agent.planning"):
        validate(cnap_config(planning="off"))
