"""`make_agent(config, action_dim)`: the agent that a training configuration names; its executor's folder and checksum."""

from __future__ import annotations

from pathlib import Path

import jax

from cnap_jax.agents.cnap import CNAPAgent, CNAPNetwork, TreeSpec
from cnap_jax.agents.networks import Agent, BaselineAgent
from cnap_jax.agents.samplers import SAMPLERS, tree_width
from cnap_jax.config import ConfigError, TrainConfig
from cnap_jax.executors import SHIPPED_EXECUTORS
from cnap_jax.gnn_executor.storage import default_executor_root, load_executor, params_sha256


def make_agent(config: TrainConfig, action_dim: int) -> Agent:
    """The agent named by `config.agent.kind`; CNAP loads its pre-trained executor here.

    The baseline with CNAP's pre-trained encoder and TransE loss but no executor (the authors'
    PPO baseline, `include_transe=True`) is the CNAP agent with `agent.planning` 'none': the
    same pre-training and auxiliary loss, and heads on z alone.
    """
    agent = config.agent
    if agent.kind == "ppo":
        return BaselineAgent(
            action_dim=action_dim,
            num_bins=agent.num_bins,
            hidden_size=agent.hidden_size,
            embedding_size=agent.embedding_size,
            policy_init=agent.policy_head_init,
        )
    width = tree_width(agent, action_dim)
    if SAMPLERS[agent.samplers[0]].expands_every_action and width > agent.expand_all_limit:
        raise ConfigError(
            f"agent.sampler {agent.samplers[0]} would expand N^D = {agent.num_bins}^{action_dim} = {width} actions per "
            f"node, more than agent.expand_all_limit ({agent.expand_all_limit}); choose another sampler (--sampler) or fewer bins (--bins), or raise agent.expand_all_limit in the Python API."
        )
    if agent.tree_precision not in ("default", "F32_F32_F32") and jax.default_backend() == "cpu":
        raise ConfigError(f"agent.tree_precision {agent.tree_precision} needs a GPU: the CPU computes matmuls in float32 only.")
    folder = executor_folder(agent.executor)
    processor_params, manifest = load_executor(folder.name, folder.parent)
    tree = TreeSpec(
        action_dim=action_dim,
        num_bins=agent.num_bins,
        num_neighbours=width,
        depth=agent.gnn_steps,
        samplers=agent.samplers,
        gumbel_temperature=agent.gumbel_temperature,
        gamma=config.ppo.gamma,
    )
    network = CNAPNetwork(
        tree=tree,
        hidden_size=agent.hidden_size,
        embedding_size=agent.embedding_size,
        transition_hidden_size=agent.transition_hidden_size,
        executor_hidden_size=manifest["hidden"],
        policy_init=agent.policy_head_init,
        planning=agent.planning,
    )
    return CNAPAgent(
        network=network,
        processor_params=processor_params,
        transition_coef=agent.transition_coef,
        transition_hinge=agent.transition_hinge,
        transition_sigma=agent.transition_sigma,
        tree_precision=None if agent.tree_precision == "default" else agent.tree_precision,
    )


def executor_folder(executor: str) -> Path:
    """The folder that `agent.executor` names: a shipped executor's, or the path given."""
    return default_executor_root() / executor if executor in SHIPPED_EXECUTORS else Path(executor).absolute()


def executor_checksum(agent: Agent) -> str | None:
    """`params_sha256` of the agent's frozen processor, which run folders record; None for an agent without one."""
    return params_sha256(agent.processor_params) if isinstance(agent, CNAPAgent) else None
