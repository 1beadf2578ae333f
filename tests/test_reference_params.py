"""Bit-for-bit guard: tiny MountainCar PPO and CNAP runs end with the same parameters as when recorded.

A refactor or a speed change that keeps behaviour must keep these SHA-256s; one that changes
behaviour on purpose records the new ones here, and says why in its commit. The hashes are
of the CPU build of the pinned jax (`pyproject.toml`); other backends round differently.
"""

import dataclasses
import hashlib

import jax
import numpy as np
import pytest

from cnap_jax.config import AgentConfig, PPOConfig, TrainConfig
from cnap_jax.training.loop import make_train

PPO = TrainConfig(
    env="mountaincar", episode_length=20, num_seeds=2,
    ppo=PPOConfig(total_steps=3 * 2 * 16, num_envs=2, unroll_length=16, num_epochs=2, num_minibatches=2,
                  learning_rate=1e-3, entropy_coef=0.01),
    agent=AgentConfig(num_bins=5, hidden_size=16, embedding_size=8),
)
CNAP = dataclasses.replace(PPO, agent=dataclasses.replace(
    PPO.agent, kind="cnap", sampler="expand_all", pretrain_episodes=4, pretrain_epochs=1, pretrain_minibatch_size=16))
# Recorded at 24bbc0f (jax 0.10.2, CPU); unchanged by the ablation options of 6799191.
RECORDED = {
    "ppo": "f27c7c031787ac6e5778e0e3f525294f185bd441c0517edaf8347bf8ea46f90e",
    "cnap": "9fb5de7d0c23398a9727ff25e9eea2606019a82351561662e9dce489ba8515d3",
}


def params_sha256(config: TrainConfig) -> str:
    """SHA-256 over the final parameters' key paths, dtypes, shapes and bytes, for 2 seeds."""
    trainer = make_train(config)
    states, _ = jax.jit(trainer.train_seeds)(jax.random.split(jax.random.PRNGKey(0), config.num_seeds))
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(jax.device_get(states.params)):
        leaf = np.asarray(leaf)
        digest.update(f"{jax.tree_util.keystr(path)}|{leaf.dtype}|{leaf.shape}|".encode())
        digest.update(leaf.tobytes())
    return digest.hexdigest()


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the hashes are the CPU backend's")
@pytest.mark.parametrize("name, config", [("ppo", PPO), ("cnap", CNAP)])
def test_final_parameters_are_bit_for_bit_the_recorded_ones(name, config):
    assert params_sha256(config) == RECORDED[name]
