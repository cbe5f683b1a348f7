"""Swimmer: Gymnasium's ``Swimmer-v5``, on either physics backend.

Same model file (``swimmer.xml``, RK4, a viscous fluid: viscosity 0.1, density 4000),
frame skip 4, observation ``qpos[2:] ++ qvel`` (8 dims), reward
``forward_reward_weight * x_velocity - ctrl_cost_weight * |action|^2`` with the x velocity
of the front tip (``qpos[0]``), no termination, reset noise uniform on qpos and qvel. The
native backend runs the file's solver (Newton 100 / 50) and is Gymnasium's step exactly;
MJX runs Newton with 4 / 8 (line-search) iterations, in float32.
"""

from __future__ import annotations

from typing import Any

import jax

from envs.mujoco import MujocoEnv


class Swimmer(MujocoEnv):
    """Swim forward as fast as possible in a viscous fluid."""

    episode_length: int = 1000
    #: The reset observation and metrics read only qpos and qvel (see ``MujocoEnv``).
    reset_forward: bool = False

    def __init__(
        self,
        xml_file: str = "swimmer.xml",
        frame_skip: int = 4,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 1e-4,
        reset_noise_scale: float = 0.1,
        exclude_current_positions_from_observation: bool = True,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = exclude_current_positions_from_observation

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.uniform_noise(key, self._reset_noise_scale)

    @staticmethod
    def _position_info(qpos: Any, xp: Any) -> dict[str, Any]:
        return {
            "x_position": qpos[..., 0],
            "y_position": qpos[..., 1],
            "distance_from_origin": xp.linalg.norm(qpos[..., 0:2], axis=-1),
        }

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        info = self._position_info(d.qpos, xp)
        return {**info, "x_velocity": zero, "y_velocity": zero, "reward_forward": zero, "reward_ctrl": zero}

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        xy_velocity = (after.qpos[..., 0:2] - before.qpos[..., 0:2]) / self.dt
        forward_reward = self._forward_reward_weight * xy_velocity[..., 0]
        ctrl_cost = self._ctrl_cost_weight * xp.sum(xp.square(action), axis=-1)
        reward = forward_reward - ctrl_cost
        metrics = {
            **self._position_info(after.qpos, xp),
            "x_velocity": xy_velocity[..., 0],
            "y_velocity": xy_velocity[..., 1],
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
        }
        return reward, self.no_termination(after, xp), metrics

    def observe(self, d: Any, xp: Any) -> Any:
        qpos = d.qpos[..., 2:] if self._exclude_current_positions_from_observation else d.qpos
        return xp.concatenate([qpos, d.qvel], axis=-1)
