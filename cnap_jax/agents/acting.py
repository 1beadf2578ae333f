"""Acting: the one way from observations to environment actions, for training, evaluation and loaded policies.

`act` is the pipeline (as brax's `make_inference_fn`): apply the agent to a batch of
observations, sample each dimension's bin (or take the most likely one), score the bins
under the policy and decode them to continuous actions with the agent's own number of
bins. `batched_apply` is its first step alone, for the forward passes that replay stored
keys (the update) or need values only (the bootstrap).

The caller splits its key into the agent's key and the sampling key: the training loop
splits three ways and evaluation two; changing either changes every result bit for bit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import chex
import flax.struct
import jax
import jax.numpy as jnp

from cnap_jax.agents import distributions
from cnap_jax.agents.discretization import bins_to_actions
from cnap_jax.agents.networks import Agent, AgentOutput, Params

if TYPE_CHECKING:
    from cnap_jax.envs import Box


@flax.struct.dataclass
class Acted:
    """What `act` computed for a batch of B observations.

    Attributes:
      agent_keys: `[B, 2]` the key `agent.apply` got for each observation; the update replays them.
      output: the agent's outputs, logits `[B, D, N]`, values `[B]` and aux `[B]`.
      bins: `[B, D]` int32, the chosen bin of every action dimension.
      log_prob: `[B]` log-probability of `bins` under the policy.
      actions: `[B, D]` float32, `bins` decoded to continuous actions.
    """

    agent_keys: jax.Array
    output: AgentOutput
    bins: jax.Array
    log_prob: jax.Array
    actions: jax.Array


def batched_apply(agent: Agent, params: Params, obs: jax.Array, agent_keys: jax.Array) -> AgentOutput:
    """`agent.apply` of one set of parameters on observations `[B, O]` with one key each `[B, 2]`."""
    return jax.vmap(agent.apply, in_axes=(None, 0, 0))(params, obs, agent_keys)


def act(
    agent: Agent,
    params: Params,
    obs: jax.Array,
    agent_key: jax.Array,
    sample_key: jax.Array,
    *,
    action_spec: Box,
    greedy: bool | jax.Array = False,
) -> Acted:
    """Acts on a batch of (normalized) observations.

    Args:
      agent: the agent; its `num_bins` decodes the bins.
      params: its parameters (one seed's).
      obs: `[B, O]` observations as the agent sees them.
      agent_key: split into one key per observation for `agent.apply` (CNAP's planning tree).
      sample_key: split into one key per observation for sampling the bins.
      action_spec: the environment's action box `[D]`, which the bins span.
      greedy: take each dimension's most likely bin instead of sampling; may be traced.

    Returns:
      The keys, outputs, bins `[B, D]`, their log-probabilities `[B]` and actions `[B, D]`.
    """
    batch = obs.shape[0]
    agent_keys = jax.random.split(agent_key, batch)
    output = batched_apply(agent, params, obs, agent_keys)
    chex.assert_shape(output.logits, (batch, None, agent.num_bins))
    sampled = jax.vmap(distributions.sample)(jax.random.split(sample_key, batch), output.logits)
    bins = jnp.where(greedy, jax.vmap(distributions.mode)(output.logits), sampled)
    log_prob = jax.vmap(distributions.log_prob)(output.logits, bins)
    actions = bins_to_actions(bins, action_spec.low, action_spec.high, agent.num_bins)
    return Acted(agent_keys=agent_keys, output=output, bins=bins, log_prob=log_prob, actions=actions)
