"""Walker2d: Gymnasium's ``Walker2d-v5``, on either physics backend.

Same model file (``walker2d_v5.xml``, RK4; v5's file gives both feet friction 1.9),
frame skip 4, observation ``qpos[1:] ++ clip(qvel, -10, 10)`` (17 dims), reward
``forward + healthy - ctrl`` with the healthy reward paid only while healthy,
termination when unhealthy (z and angle ranges, strict inequalities), reset noise
uniform on qpos and qvel. The native backend runs the file's solver (Newton 100 / 50)
and is Gymnasium's step exactly; MJX runs Newton with 4 / 8 (line-search) iterations,
in float32.
"""

from __future__ import annotations

from typing import Any

import jax

from envs.mujoco import MujocoEnv


class Walker2d(MujocoEnv):
    """Walk forward on two legs without falling."""

    episode_length: int = 1000
    #: The reset observation and metrics read only qpos and qvel (see ``MujocoEnv``).
    reset_forward: bool = False

    def __init__(
        self,
        xml_file: str = "walker2d_v5.xml",
        frame_skip: int = 4,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 1e-3,
        healthy_reward: float = 1.0,
        terminate_when_unhealthy: bool = True,
        healthy_z_range: tuple[float, float] = (0.8, 2.0),
        healthy_angle_range: tuple[float, float] = (-1.0, 1.0),
        reset_noise_scale: float = 5e-3,
        exclude_current_positions_from_observation: bool = True,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._healthy_reward = healthy_reward
        self._terminate_when_unhealthy = terminate_when_unhealthy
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
        z, angle = after.qpos[..., 1], after.qpos[..., 2]
        min_z, max_z = self._healthy_z_range
        min_angle, max_angle = self._healthy_angle_range
        is_healthy = (min_z < z) & (z < max_z) & (min_angle < angle) & (angle < max_angle)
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

    def observe(self, d: Any, xp: Any) -> Any:
        qpos = d.qpos[..., 1:] if self._exclude_current_positions_from_observation else d.qpos
        return xp.concatenate([qpos, xp.clip(d.qvel, -10.0, 10.0)], axis=-1)
