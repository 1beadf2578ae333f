"""Trains the tiny MountainCar PPO and CNAP runs of tests/test_reference_params.py and prints one JSON
line: each run's SHA-256 over its final parameters' key paths, dtypes, shapes and bytes, for 2 seeds.

A process of its own, so that it compiles under the user's XLA flags, not the test suite's (tests/conftest.py).
"""

import dataclasses
import hashlib
import json

import jax
import numpy as np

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


def params_sha256(config: TrainConfig) -> str:
    trainer = make_train(config)
    states, _ = jax.jit(trainer.train_seeds)(jax.random.split(jax.random.PRNGKey(0), config.num_seeds))
    digest = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_leaves_with_path(jax.device_get(states.params)):
        leaf = np.asarray(leaf)
        digest.update(f"{jax.tree_util.keystr(path)}|{leaf.dtype}|{leaf.shape}|".encode())
        digest.update(leaf.tobytes())
    return digest.hexdigest()


print(json.dumps({"ppo": params_sha256(PPO), "cnap": params_sha256(CNAP)}))
