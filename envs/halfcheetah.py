"""HalfCheetah: Gymnasium's ``HalfCheetah-v5``, on either physics backend.

Same model file (``half_cheetah.xml``), frame skip 5, observation
``qpos[1:] ++ qvel`` (17 dims), reward ``forward_reward_weight * x_velocity -
ctrl_cost_weight * |action|^2``, no termination, reset noise uniform on qpos
and Gaussian on qvel. The native backend runs the file's solver (Newton 100 / 50)
and is Gymnasium's step exactly; MJX runs Newton with 4 / 8 (line-search)
iterations by default, in float32 (docs/BENCHMARKS.md#mjx-solver-settings-speed-and-fidelity).
"""

from __future__ import annotations

from typing import Any

import jax

from envs.mujoco import MujocoEnv


class HalfCheetah(MujocoEnv):
    """Run forward as fast as possible on a planar cheetah."""

    episode_length: int = 1000
    #: The reset observation and metrics read only qpos and qvel (see ``MujocoEnv``).
    reset_forward: bool = False

    def __init__(
        self,
        xml_file: str = "half_cheetah.xml",
        frame_skip: int = 5,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 0.1,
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
        return self.uniform_noise(key, self._reset_noise_scale, qvel_normal=True)

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        return {"x_position": d.qpos[..., 0], "x_velocity": zero, "reward_forward": zero, "reward_ctrl": zero}

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        x_velocity = (after.qpos[..., 0] - before.qpos[..., 0]) / self.dt
        forward_reward = self._forward_reward_weight * x_velocity
        ctrl_cost = self._ctrl_cost_weight * xp.sum(xp.square(action), axis=-1)
        reward = forward_reward - ctrl_cost
        metrics = {
            "x_position": after.qpos[..., 0],
            "x_velocity": x_velocity,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
        }
        return reward, self.no_termination(after, xp), metrics

    def observe(self, d: Any, xp: Any) -> Any:
        qpos = d.qpos[..., 1:] if self._exclude_current_positions_from_observation else d.qpos
        return xp.concatenate([qpos, d.qvel], axis=-1)
