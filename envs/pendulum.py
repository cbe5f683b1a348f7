"""InvertedPendulum and InvertedDoublePendulum: Gymnasium's ``InvertedPendulum-v5`` and
``InvertedDoublePendulum-v5``, on either physics backend.

InvertedPendulum: ``inverted_pendulum.xml`` (RK4, timestep 0.02, the cart's force in
[-3, 3]), frame skip 2, observation ``qpos ++ qvel`` (4 dims), reward 1 for every step
that leaves the pole upright (``|angle| <= 0.2`` and a finite observation), 0 and
termination for the step that does not. InvertedDoublePendulum: ``inverted_double_pendulum.xml``
(RK4, timestep 0.01), frame skip 5, observation ``x ++ sin(angles) ++ cos(angles) ++
clip(qvel, -10, 10) ++ clip(qfrc_constraint, -10, 10)[:1]`` (9 dims), reward ``healthy_reward``
while the tip (site ``tip``) is above 1, minus a distance penalty of the tip from (0, 2) and a
velocity penalty of the two hinges; terminates when the tip's height is at most 1. Both reset
with uniform noise on qpos and uniform (InvertedPendulum) or Gaussian (InvertedDoublePendulum)
noise on qvel. The native backend runs the files' solver (Newton 100 / 50) and is Gymnasium's
step exactly; MJX runs Newton with 4 / 8 (line-search) iterations, in float32.
"""

from __future__ import annotations

from typing import Any

import jax

from envs.mujoco import MujocoEnv


class InvertedPendulum(MujocoEnv):
    """Balance a pole on a cart."""

    episode_length: int = 1000
    #: The reset observation and metrics read only qpos and qvel (see ``MujocoEnv``).
    reset_forward: bool = False

    def __init__(
        self,
        xml_file: str = "inverted_pendulum.xml",
        frame_skip: int = 2,
        reset_noise_scale: float = 0.01,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._reset_noise_scale = reset_noise_scale

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.uniform_noise(key, self._reset_noise_scale)

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        return {"reward_survive": xp.zeros_like(d.qpos[..., 0])}

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        obs = self.observe(after, xp)
        terminated = xp.logical_not(xp.all(xp.isfinite(obs), axis=-1)) | (xp.abs(obs[..., 1]) > 0.2)
        reward = xp.where(terminated, 0.0, 1.0)
        return reward, terminated, {"reward_survive": reward}

    def observe(self, d: Any, xp: Any) -> Any:
        return xp.concatenate([d.qpos, d.qvel], axis=-1)


class InvertedDoublePendulum(MujocoEnv):
    """Balance two poles, one on top of the other, on a cart."""

    episode_length: int = 1000
    fields = ("site_xpos", "qfrc_constraint")

    def __init__(
        self,
        xml_file: str = "inverted_double_pendulum.xml",
        frame_skip: int = 5,
        healthy_reward: float = 10.0,
        reset_noise_scale: float = 0.1,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._healthy_reward = healthy_reward
        self._reset_noise_scale = reset_noise_scale

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.uniform_noise(key, self._reset_noise_scale, qvel_normal=True)

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        return {"reward_survive": zero, "distance_penalty": zero, "velocity_penalty": zero}

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        x, y = after.site_xpos[..., 0, 0], after.site_xpos[..., 0, 2]
        terminated = y <= 1
        v1, v2 = after.qvel[..., 1], after.qvel[..., 2]
        dist_penalty = 0.01 * x**2 + (y - 2) ** 2
        vel_penalty = 1e-3 * v1**2 + 5e-3 * v2**2
        alive_bonus = xp.where(terminated, 0.0, self._healthy_reward)
        reward = alive_bonus - dist_penalty - vel_penalty
        metrics = {"reward_survive": alive_bonus, "distance_penalty": -dist_penalty, "velocity_penalty": -vel_penalty}
        return reward, terminated, metrics

    def observe(self, d: Any, xp: Any) -> Any:
        angles = d.qpos[..., 1:]
        parts = [
            d.qpos[..., :1],
            xp.sin(angles),
            xp.cos(angles),
            xp.clip(d.qvel, -10.0, 10.0),
            xp.clip(d.qfrc_constraint, -10.0, 10.0)[..., :1],
        ]
        return xp.concatenate(parts, axis=-1)
