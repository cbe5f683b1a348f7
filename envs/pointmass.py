"""PointMass: a tiny pure-JAX task that compiles in seconds, for tests.

A point in the plane with velocity, pushed by a force. It starts uniformly in
``[-1, 1]^2`` at rest and is rewarded for staying near the origin:
``reward = 1 - min(|pos|, 1) - ctrl_cost_weight * |action|^2``. Leaving the
disk of radius ``bound`` terminates the episode, so reward that would have
followed is lost: terminations and truncations (time limit) both occur.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import Env, State


class PointMass(Env):
    """2-D point mass; observation ``[x, y, vx, vy]``, action a force in ``[-1, 1]^2``."""

    episode_length = 100

    def __init__(self, dt: float = 0.1, ctrl_cost_weight: float = 0.01, bound: float = 2.0, damping: float = 0.1):
        self.dt = float(dt)
        self.ctrl_cost_weight = float(ctrl_cost_weight)
        self.bound = float(bound)
        self.damping = float(damping)

    @property
    def action_size(self) -> int:
        return 2

    def reset(self, key: jax.Array) -> State:
        pos = jax.random.uniform(key, (2,), jnp.float32, -1.0, 1.0)
        physics = jnp.concatenate([pos, jnp.zeros(2, jnp.float32)])
        zero = jnp.zeros((), jnp.float32)
        metrics = {"reward_dist": zero, "reward_ctrl": zero}
        return State(physics, physics, zero, jnp.zeros((), bool), metrics, key)

    def step(self, state: State, action: jax.Array) -> State:
        pos, vel = state.physics[:2], state.physics[2:]
        force = jnp.clip(action, -1.0, 1.0)
        vel = (1.0 - self.damping) * vel + self.dt * force
        pos = pos + self.dt * vel
        physics = jnp.concatenate([pos, vel])
        dist = jnp.linalg.norm(pos)
        reward_dist = 1.0 - jnp.minimum(dist, 1.0)
        reward_ctrl = -self.ctrl_cost_weight * jnp.sum(jnp.square(action))
        metrics = {"reward_dist": reward_dist, "reward_ctrl": reward_ctrl}
        return state.replace(
            physics=physics,
            obs=physics,
            reward=reward_dist + reward_ctrl,
            terminated=dist > self.bound,
            metrics=metrics,
        )
