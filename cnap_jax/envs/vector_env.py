"""`VectorEnv`: B copies of one `EnvCore` stepped in lockstep, with a time limit and automatic resets."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from cnap_jax.envs.core import EnvCore


@flax.struct.dataclass
class EnvState:
    """State of B environments stepped in lockstep; every field has leading axis [B].

    Attributes:
        inner: env-specific pytree (physics state).
        obs: [B, O] float32, observation the agent acts on next (after auto-reset).
        reward: [B] float32, reward of the last step (0 right after reset).
        terminated: [B] bool, the last step reached a terminal state.
        truncated: [B] bool, the last step hit the time limit and did NOT terminate.
        final_obs: [B, O] float32, observation reached by the last step, before any auto-reset
            (equal to `obs` where the episode goes on). Bootstrap truncated episodes from it.
        episode_step: [B] int32, steps taken in the current episode.
        episode_return: [B] float32, undiscounted return so far in the current episode.
        completed_return: [B] float32, return of the episode that ended at this step (0 where
            none ended).
        completed_length: [B] int32, length of the episode that ended at this step (0 where
            none ended).
        next_inner: env-specific pytree, the state an env restarts from when its episode ends.
        next_obs: [B, O] float32, the observation of `next_inner`.
        key: [B, 2] uint32, raw PRNG key of each env, split whenever its `next_inner` is drawn.
    """

    inner: Any
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    episode_step: jax.Array
    episode_return: jax.Array
    completed_return: jax.Array
    completed_length: jax.Array
    next_inner: Any
    next_obs: jax.Array
    key: jax.Array


def _strip_weak_types(tree: Any) -> Any:
    """Makes every leaf a strongly typed array of its dtype.

    Python scalars in env code give weakly typed arrays; a state whose leaves change between weak
    and strong from one step to the next makes jit compile the step again (brax's PPO does the
    same for this reason).
    """

    def strong(leaf):
        leaf = jnp.asarray(leaf)
        return leaf.astype(leaf.dtype)

    return jax.tree.map(strong, tree)


def _where_done(done: jax.Array, if_done: Any, if_not_done: Any) -> Any:
    """Per env, picks the pytree `if_done` where done [B] holds, else `if_not_done`."""

    def select(leaf_if_done, leaf_if_not_done):
        mask = done.reshape(done.shape + (1,) * (leaf_if_done.ndim - 1))
        return jnp.where(mask, leaf_if_done, leaf_if_not_done)

    return jax.tree.map(select, if_done, if_not_done)


def _split_each(keys: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Splits raw keys [B, 2] into (carried keys [B, 2], keys to use now [B, 2])."""
    split = jax.vmap(jax.random.split)(keys)
    return split[:, 0], split[:, 1]


class VectorEnv:
    """num_envs copies of one environment with a time limit and automatic resets.

    `reset` and `step` are pure and jittable; the object itself only holds static
    configuration, so it is hashable and safe to close over in jitted code.

    Attributes:
        name: one of `ENV_NAMES`.
        num_envs: B, the number of environments stepped together.
        observation_size: O, the length of one observation.
        action_spec: the box actions are clipped to, of dimension D.
        episode_length: the time limit; an episode still running after this many steps is
            truncated.
    """

    def __init__(self, name: str, num_envs: int, episode_length: int, core: EnvCore):
        self.name = name
        self.num_envs = num_envs
        self.episode_length = episode_length
        self.action_spec = core.action_spec
        self._core = core
        one_key = jax.ShapeDtypeStruct((2,), jnp.uint32)
        self.observation_size = jax.eval_shape(core.reset, one_key)[1].shape[-1]

    def __repr__(self) -> str:
        return (
            f"VectorEnv(name={self.name!r}, num_envs={self.num_envs}, "
            f"episode_length={self.episode_length})"
        )

    def _reset_each(self, keys: jax.Array) -> tuple[Any, jax.Array]:
        inner, obs = jax.vmap(self._core.reset)(keys)
        return _strip_weak_types((inner, obs.astype(jnp.float32)))

    def reset(self, key: jax.Array) -> EnvState:
        """Starts B new episodes.

        Args:
            key: one PRNG key, raw ([2] uint32) or typed.

        Returns:
            The state of B freshly reset envs, each from its own random draw, and the states
            they restart from after their first episode, drawn apart.
        """
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        env_keys, reset_keys = _split_each(jax.random.split(key, self.num_envs))
        carried_keys, next_keys = _split_each(env_keys)
        # One batch of 2B resets rather than two of B: the core's reset (MJX's forward pass) is
        # then in the program once, which halves its compilation.
        both = self._reset_each(jnp.concatenate([reset_keys, next_keys]))
        inner, obs = jax.tree.map(lambda leaf: leaf[: self.num_envs], both)
        next_inner, next_obs = jax.tree.map(lambda leaf: leaf[self.num_envs :], both)
        zeros = jnp.zeros(self.num_envs, jnp.float32)
        no = jnp.zeros(self.num_envs, bool)
        no_steps = jnp.zeros(self.num_envs, jnp.int32)
        return EnvState(
            inner=inner,
            obs=obs,
            reward=zeros,
            terminated=no,
            truncated=no,
            final_obs=obs,
            episode_step=no_steps,
            episode_return=zeros,
            completed_return=zeros,
            completed_length=no_steps,
            next_inner=next_inner,
            next_obs=next_obs,
            key=carried_keys,
        )

    def refresh_resets(self, state: EnvState) -> EnvState:
        """Draws a new random initial state for every env to restart from when its episode ends.

        Between two refreshes an env that finishes twice restarts from the same state; the
        trainer refreshes once per rollout.
        """
        carried_keys, next_keys = _split_each(state.key)
        next_inner, next_obs = self._reset_each(next_keys)
        return state.replace(next_inner=next_inner, next_obs=next_obs, key=carried_keys)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """Steps all B envs once and resets those whose episode ended.

        B is the state's: any batch of this env's states steps, as `runs.episodes` steps the
        envs of several seeds and modes as one.

        Args:
            state: the current state.
            action: [B, D] float32; clipped to `action_spec` here, except by an env that
                clips what its reference clips itself (MountainCar, whose cost is of the raw action).

        Returns:
            The next state. Where an episode ended, `final_obs` holds its last observation,
            `completed_return`/`completed_length` its return and length, and `inner`/`obs` the
            env's `next_inner`/`next_obs`.
        """
        spec = self.action_spec
        action = jnp.asarray(action, jnp.float32)
        if not self._core.clips_actions:
            action = jnp.clip(action, spec.low, spec.high)
        inner, obs, reward, terminated = jax.vmap(self._core.step)(state.inner, action)
        inner, obs, reward, terminated = _strip_weak_types(
            (inner, obs.astype(jnp.float32), reward.astype(jnp.float32), terminated.astype(bool))
        )
        episode_step = state.episode_step + 1
        episode_return = state.episode_return + reward
        truncated = (episode_step >= self.episode_length) & ~terminated
        done = terminated | truncated

        # The initial states are drawn in advance: a batched MJX reset costs up to a quarter of
        # a step, and a lax.cond that skipped it on steps where no env finished would become a
        # select, computing it at every step, under the trainer's vmap over seeds.
        restarted_inner, restarted_obs = _where_done(done, (state.next_inner, state.next_obs), (inner, obs))
        return EnvState(
            inner=restarted_inner,
            obs=restarted_obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            final_obs=obs,
            episode_step=jnp.where(done, 0, episode_step),
            episode_return=jnp.where(done, 0.0, episode_return),
            completed_return=jnp.where(done, episode_return, 0.0),
            completed_length=jnp.where(done, episode_step, 0),
            next_inner=state.next_inner,
            next_obs=state.next_obs,
            key=state.key,
        )
