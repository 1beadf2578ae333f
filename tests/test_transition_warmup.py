"""CNAP's transition pre-training on random episodes, inside `Trainer.init`, and one result serving several variants."""

import jax
import numpy as np
import pytest

from cnap_jax.config import ConfigError
from cnap_jax.training.loop import make_train
from tiny_runs import cnap_config


def test_transition_pretraining_runs_in_init():
    trainer = make_train(cnap_config("expand_all", pretrain_episodes=3, pretrain_epochs=2, pretrain_minibatch_size=4))
    fresh = jax.jit(trainer.agent.init, static_argnums=1)(jax.random.split(jax.random.PRNGKey(0), 4)[0], 2)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    assert not np.allclose(state.params["params"]["transition"]["Dense_0"]["kernel"], fresh["params"]["transition"]["Dense_0"]["kernel"])
    assert np.asarray(state.obs_stats.count) > 3 * 6


def test_pretraining_serves_variants_with_other_executor_sampler_and_depth():
    pretraining = dict(pretrain_episodes=3, pretrain_epochs=2, pretrain_minibatch_size=4)
    mine = make_train(cnap_config("expand_all", executor="binary", gnn_steps=2, **pretraining))
    other = make_train(cnap_config("manual_gaussian", executor="erdos_renyi", **pretraining))
    key = jax.random.PRNGKey(1)
    alone = jax.jit(mine.init)(key)
    shared = jax.jit(mine.init)(key, jax.jit(other.pretrained)(key))
    for a, b in zip(jax.tree.leaves((alone.params, alone.obs_stats)), jax.tree.leaves((shared.params, shared.obs_stats))):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    with pytest.raises(ConfigError, match="pretrain_episodes"):
        make_train(cnap_config()).pretrained(key)
