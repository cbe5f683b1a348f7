"""Hopper: Gymnasium's ``Hopper-v5``, on either physics backend.

Same model file (``hopper.xml``, RK4), frame skip 4, observation
``qpos[1:] ++ clip(qvel, -10, 10)`` (11 dims), reward ``forward + healthy -
ctrl`` with the healthy reward paid only while healthy, termination when
unhealthy (state, z and angle ranges, strict inequalities), reset noise
uniform on qpos and qvel. The native backend runs the file's solver (Newton
100 / 50) and is Gymnasium's step exactly; MJX runs Newton with 4 / 8
(line-search) iterations by default, in float32
(docs/BENCHMARKS.md#mjx-solver-settings-speed-and-fidelity).
"""

from __future__ import annotations

from typing import Any

import jax

from envs.mujoco import MujocoEnv


class Hopper(MujocoEnv):
    """Hop forward on one leg without falling."""

    episode_length: int = 1000
    #: The reset observation and metrics read only qpos and qvel (see ``MujocoEnv``).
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
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._healthy_reward = healthy_reward
        self._terminate_when_unhealthy = terminate_when_unhealthy
        self._healthy_state_range = healthy_state_range
        self._healthy_z_range = healthy_z_range
        self._healthy_angle_range = healthy_angle_range
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = exclude_current_positions_from_observation

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.uniform_noise(key, self._reset_noise_scale)

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        return {
            "x_position": d.qpos[..., 0],
            "z_distance_from_origin": d.qpos[..., 1] - self.init_qpos[1],
            "x_velocity": zero,
            "reward_forward": zero,
            "reward_ctrl": zero,
            "reward_survive": zero,
        }

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        x_velocity = (after.qpos[..., 0] - before.qpos[..., 0]) / self.dt
        is_healthy = self._is_healthy(after, xp)
        forward_reward = self._forward_reward_weight * x_velocity
        healthy_reward = xp.where(is_healthy, self._healthy_reward, 0.0)
        rewards = forward_reward + healthy_reward
        ctrl_cost = self._ctrl_cost_weight * xp.sum(xp.square(action), axis=-1)
        reward = rewards - ctrl_cost
        terminated = xp.logical_and(xp.logical_not(is_healthy), self._terminate_when_unhealthy)
        metrics = {
            "x_position": after.qpos[..., 0],
            "z_distance_from_origin": after.qpos[..., 1] - self.init_qpos[1],
            "x_velocity": x_velocity,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
            "reward_survive": healthy_reward,
        }
        return reward, terminated, metrics

    def _is_healthy(self, d: Any, xp: Any) -> Any:
        z, angle = d.qpos[..., 1], d.qpos[..., 2]
        state = xp.concatenate([d.qpos, d.qvel], axis=-1)[..., 2:]
        min_state, max_state = self._healthy_state_range
        min_z, max_z = self._healthy_z_range
        min_angle, max_angle = self._healthy_angle_range
        healthy_state = xp.all((min_state < state) & (state < max_state), axis=-1)
        healthy_z = (min_z < z) & (z < max_z)
        healthy_angle = (min_angle < angle) & (angle < max_angle)
        return healthy_state & healthy_z & healthy_angle

    def observe(self, d: Any, xp: Any) -> Any:
        qpos = d.qpos[..., 1:] if self._exclude_current_positions_from_observation else d.qpos
        qvel = xp.clip(d.qvel, -10.0, 10.0)
        return xp.concatenate([qpos, qvel], axis=-1)
