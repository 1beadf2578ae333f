"""gymnasium's MountainCarContinuous-v0 in plain JAX."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cnap_jax.envs.core import Box, EnvCore


def mountaincar_core() -> EnvCore:
    """gymnasium's MountainCarContinuous-v0 (continuous_mountain_car.py), step for step.

    inner is [2] float32 (position, velocity), which is also the observation.
    """
    min_position, max_position = -1.2, 0.6
    max_speed = 0.07
    goal_position, goal_velocity = 0.45, 0.0
    power = 0.0015

    def reset(key: jax.Array) -> tuple[jax.Array, jax.Array]:
        position = jax.random.uniform(key, (), jnp.float32, minval=-0.6, maxval=-0.4)
        inner = jnp.stack([position, jnp.zeros((), jnp.float32)])
        return inner, inner

    def step(inner: jax.Array, action: jax.Array):
        position, velocity = inner[0], inner[1]
        force = jnp.clip(action[0], -1.0, 1.0)
        velocity = velocity + force * power - 0.0025 * jnp.cos(3 * position)
        velocity = jnp.clip(velocity, -max_speed, max_speed)
        position = jnp.clip(position + velocity, min_position, max_position)
        # Inelastic left wall, under gymnasium's condition: stopped only while pressing into it.
        velocity = jnp.where((position == min_position) & (velocity < 0), 0.0, velocity)
        terminated = (position >= goal_position) & (velocity >= goal_velocity)
        reward = jnp.where(terminated, 100.0, 0.0) - 0.1 * action[0] ** 2
        inner = jnp.stack([position, velocity])
        return inner, inner, reward, terminated

    return EnvCore(reset, step, Box(low=[-1.0], high=[1.0]), default_episode_length=999, clips_actions=True)
