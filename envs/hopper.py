"""Hopper: MJX version of Gymnasium's ``Hopper-v5``.

Same model file (``hopper.xml``, RK4), frame skip 4, observation
``qpos[1:] ++ clip(qvel, -10, 10)`` (11 dims), reward ``forward + healthy -
ctrl`` with the healthy reward paid only while healthy, termination when
unhealthy (state, z and angle ranges, strict inequalities), reset noise
uniform on qpos and qvel. Known difference: the constraint solver is set
explicitly, Newton with 4 / 8 (line-search) iterations by default against the file's
100 / 50 (the same steps to 5e-6, 3x faster; README, Solver settings), and
computed in float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import State
from envs.mujoco import MjxEnv, mjx


class Hopper(MjxEnv):
    """Hop forward on one leg without falling."""

    episode_length: int = 1000
    #: The reset observation and metrics read only qpos and qvel (see ``MjxEnv``).
    reset_forward: bool = False

    def __init__(
        self,
        xml_file: str = "hopper.xml",
        frame_skip: int = 4,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 1e-3,
        healthy_reward: float = 1.0,
        terminate_when_unhealthy: bool = True,
        healthy_state_range: tuple[float, float] = (-100.0, 100.0),
        healthy_z_range: tuple[float, float] = (0.7, float("inf")),
        healthy_angle_range: tuple[float, float] = (-0.2, 0.2),
        reset_noise_scale: float = 5e-3,
        exclude_current_positions_from_observation: bool = True,
        *,
        solver: str = "newton",
        iterations: int = 4,
        ls_iterations: int = 8,
    ) -> None:
        super().__init__(xml_file, frame_skip, solver=solver, iterations=iterations, ls_iterations=ls_iterations)
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._healthy_reward = healthy_reward
        self._terminate_when_unhealthy = terminate_when_unhealthy
        self._healthy_state_range = healthy_state_range
        self._healthy_z_range = healthy_z_range
        self._healthy_angle_range = healthy_angle_range
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = exclude_current_positions_from_observation

    def _reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self._uniform_noise(key, self._reset_noise_scale)

    def _reset_metrics(self, data: mjx.Data) -> dict[str, jax.Array]:
        zero = jnp.zeros((), jnp.float32)
        return {
            "x_position": data.qpos[0],
            "z_distance_from_origin": data.qpos[1] - self.init_qpos[1],
            "x_velocity": zero,
            "reward_forward": zero,
            "reward_ctrl": zero,
            "reward_survive": zero,
        }

    def step(self, state: State, action: jax.Array) -> State:
        data0 = state.physics
        data = self._step_physics(data0, action)
        x_velocity = (data.qpos[0] - data0.qpos[0]) / self.dt
        is_healthy = self._is_healthy(data)
        forward_reward = self._forward_reward_weight * x_velocity
        healthy_reward = is_healthy.astype(jnp.float32) * self._healthy_reward
        ctrl_cost = self._ctrl_cost_weight * jnp.sum(jnp.square(action))
        reward = forward_reward + healthy_reward - ctrl_cost
        terminated = jnp.logical_and(jnp.logical_not(is_healthy), self._terminate_when_unhealthy)
        metrics = {
            "x_position": data.qpos[0],
            "z_distance_from_origin": data.qpos[1] - self.init_qpos[1],
            "x_velocity": x_velocity,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
            "reward_survive": healthy_reward,
        }
        return state.replace(
            physics=data,
            obs=self._get_obs(data),
            reward=reward.astype(jnp.float32),
            terminated=terminated,
            metrics=metrics,
        )

    def _is_healthy(self, data: mjx.Data) -> jax.Array:
        z, angle = data.qpos[1], data.qpos[2]
        state = jnp.concatenate([data.qpos, data.qvel])[2:]
        min_state, max_state = self._healthy_state_range
        min_z, max_z = self._healthy_z_range
        min_angle, max_angle = self._healthy_angle_range
        healthy_state = jnp.all((min_state < state) & (state < max_state))
        healthy_z = (min_z < z) & (z < max_z)
        healthy_angle = (min_angle < angle) & (angle < max_angle)
        return healthy_state & healthy_z & healthy_angle

    def _get_obs(self, data: mjx.Data) -> jax.Array:
        qpos = data.qpos[1:] if self._exclude_current_positions_from_observation else data.qpos
        qvel = jnp.clip(data.qvel, -10.0, 10.0)
        return jnp.concatenate([qpos, qvel]).astype(jnp.float32)
