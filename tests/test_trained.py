"""`load_policy`: a trained run's policy acts as it did in training, greedy or sampled, for the seed asked for."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cnap_jax.agents import distributions
from cnap_jax.agents.discretization import bins_to_actions
from cnap_jax.runs.episodes import act_on_raw_obs
from cnap_jax.runs.trained import load_policy
from cnap_jax.training.normalization import normalize_observations


def raw_observations(count: int) -> jax.Array:
    """MountainCar observations (position, velocity) spread over the state space."""
    key_position, key_velocity = jax.random.split(jax.random.PRNGKey(7))
    return jnp.stack(
        [
            jax.random.uniform(key_position, (count,), minval=-1.2, maxval=0.6),
            jax.random.uniform(key_velocity, (count,), minval=-0.07, maxval=0.07),
        ],
        axis=1,
    )


@pytest.mark.parametrize("seed_index", [0, 1])
def test_load_policy_acts_as_the_training_time_policy(reference_run, seed_index):
    reference = reference_run
    trainer, config = reference.trainer, reference.trainer.config
    params, obs_stats = jax.tree.map(lambda leaf: leaf[seed_index], (reference.states.params, reference.states.obs_stats))
    obs = raw_observations(16)
    key = jax.random.PRNGKey(3)

    # What the rollout computes, jitted as there: normalize with the running statistics, apply,
    # take each dimension's most likely bin, map bins to actions.
    @jax.jit
    def training_time_greedy(obs, key):
        normalized = normalize_observations(obs_stats, obs, config.normalization)
        output = jax.vmap(trainer.agent.apply, in_axes=(None, 0, 0))(params, normalized, jax.random.split(key, len(obs)))
        spec = trainer.env.action_spec
        return bins_to_actions(jax.vmap(distributions.mode)(output.logits), spec.low, spec.high, config.agent.num_bins)

    greedy = training_time_greedy(obs, key)

    policy = load_policy(reference.run_dir, seed_index=seed_index)
    np.testing.assert_array_equal(policy(obs, key), greedy)
    np.testing.assert_array_equal(policy(obs[3], key), greedy[3])
    np.testing.assert_array_equal(policy(np.asarray(obs[3]).tolist(), key), greedy[3])  # An env outside JAX.
    with pytest.raises(ValueError, match=r"obs must be \[2\] or \[B, 2\] \(mountaincar's observations\); got shape \(16, 1\)"):
        policy(obs[:, :1], key)
    assert len(np.unique(np.asarray(greedy))) > 1, "a policy that does one thing everywhere tests little"

    sampled = load_policy(reference.run_dir, seed_index=seed_index, greedy=False)
    expected = jax.jit(
        lambda obs, key: act_on_raw_obs(trainer.agent, params, obs_stats, obs, key, env=trainer.env, config=config, greedy=False)
    )(obs, key)
    np.testing.assert_array_equal(sampled(obs, key), expected)


def test_load_policy_rejects_a_seed_the_run_does_not_have(reference_run):
    with pytest.raises(ValueError, match=r"seed_index must lie in \[0, 2\)"):
        load_policy(reference_run.run_dir, seed_index=2)
    policy = load_policy(reference_run.run_dir)
    with pytest.raises(ValueError, match=r"^obs must be \[2\] or \[B, 2\] \(mountaincar's observations\); got shape \(16, 3\)\."):
        policy(np.zeros((16, 3), np.float32), jax.random.PRNGKey(0))
