"""`acting.act`: observations to bins, their log-probabilities and actions, decoded with the agent's own bins."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.agents import acting
from cnap_jax.agents.cnap import CNAPAgent, CNAPNetwork, TreeSpec
from cnap_jax.agents.networks import BaselineAgent
from cnap_jax.envs import Box

BOX = Box(np.array([-1.0, 0.0]), np.array([1.0, 3.0]))
OBS = jax.random.normal(jax.random.PRNGKey(0), (64, 3))
AGENT_KEY, SAMPLE_KEY = jax.random.split(jax.random.PRNGKey(1))


def baseline(num_bins: int = 4) -> BaselineAgent:
    return BaselineAgent(action_dim=2, num_bins=num_bins, hidden_size=8, embedding_size=8)


def test_acting_samples_with_one_key_per_observation_and_scores_the_sample():
    agent = baseline()
    params = agent.init(jax.random.PRNGKey(2), 3)
    acted = acting.act(agent, params, OBS, AGENT_KEY, SAMPLE_KEY, action_spec=BOX)
    np.testing.assert_array_equal(acted.agent_keys, jax.random.split(AGENT_KEY, 64))
    logits = acting.batched_apply(agent, params, OBS, acted.agent_keys).logits
    assert logits.shape == (64, 2, 4)
    samples = jax.vmap(lambda key, logit: jax.random.categorical(key, logit, axis=-1))(jax.random.split(SAMPLE_KEY, 64), logits)
    np.testing.assert_array_equal(acted.bins, samples)
    log_probs = jnp.take_along_axis(jax.nn.log_softmax(logits), acted.bins[..., None], axis=-1)[..., 0].sum(-1)
    np.testing.assert_allclose(acted.log_prob, log_probs, rtol=1e-6)
    assert len(np.unique(np.asarray(acted.bins))) == 4, "64 draws of near-uniform logits should reach every bin"


@pytest.mark.parametrize("num_bins", [2, 5])
def test_greedy_acting_takes_the_mode_and_decodes_it_with_the_agent_s_bins(num_bins):
    agent = baseline(num_bins)
    params = agent.init(jax.random.PRNGKey(3), 3)
    acted = acting.act(agent, params, OBS, AGENT_KEY, SAMPLE_KEY, action_spec=BOX, greedy=True)
    np.testing.assert_array_equal(acted.bins, acted.output.logits.argmax(-1))
    expected = BOX.low + np.asarray(acted.bins) / (num_bins - 1) * (BOX.high - BOX.low)
    np.testing.assert_allclose(acted.actions, expected, rtol=1e-6)
    traced = jax.jit(lambda greedy: acting.act(agent, params, OBS, AGENT_KEY, SAMPLE_KEY, action_spec=BOX, greedy=greedy).bins)
    np.testing.assert_array_equal(traced(jnp.array(True)), acted.bins)


def test_cnap_decodes_with_the_bins_of_its_tree():
    tree = TreeSpec(2, 3, 3, 1, ("uniform",), gumbel_temperature=1.0, gamma=0.9)
    network = CNAPNetwork(tree=tree, hidden_size=4, embedding_size=4, transition_hidden_size=4, executor_hidden_size=4, planning="none")
    agent = CNAPAgent(network, None, transition_coef=1e-3, transition_hinge=1.0, transition_sigma=0.5)
    params = agent.init(jax.random.PRNGKey(4), 3)
    acted = acting.act(agent, params, OBS, AGENT_KEY, SAMPLE_KEY, action_spec=BOX)
    assert agent.num_bins == 3 and acted.output.logits.shape == (64, 2, 3)
    np.testing.assert_allclose(acted.actions, BOX.low + np.asarray(acted.bins) / 2 * (BOX.high - BOX.low), rtol=1e-6)
