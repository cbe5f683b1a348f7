"""Reacher: Gymnasium's ``Reacher-v5``, on either physics backend.

Same model file (``reacher.xml``, RK4), frame skip 2, observation
``cos(q) ++ sin(q) ++ goal ++ qdot ++ (fingertip - target)[:2]`` (10 dims),
reward ``-reward_dist_weight * |fingertip - target| - reward_control_weight *
|action|^2``, no termination. The goal is uniform on the disk of radius 0.2,
the same distribution as Gymnasium's rejection sampling, drawn in closed form.
The native backend runs the file's solver (Newton 100 / 50) and is Gymnasium's
step exactly; MJX runs Newton with 2 / 4 (line-search) iterations by default, in float32
(docs/BENCHMARKS.md#mjx-solver-settings-speed-and-fidelity).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.mujoco import MujocoEnv


class Reacher(MujocoEnv):
    """Move a two-link arm's fingertip to a random target."""

    episode_length: int = 50
    mjx_solver = ("newton", 2, 4)
    fields = ("xpos",)

    def __init__(
        self,
        xml_file: str = "reacher.xml",
        frame_skip: int = 2,
        reward_dist_weight: float = 1.0,
        reward_control_weight: float = 1.0,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._reward_dist_weight = reward_dist_weight
        self._reward_control_weight = reward_control_weight
        self._fingertip_id = self.body_id("fingertip")
        self._target_id = self.body_id("target")

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        key_qpos, key_radius, key_angle, key_qvel = jax.random.split(key, 4)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self.init_qpos.astype(np.float32) + jax.random.uniform(key_qpos, (nq,), jnp.float32, -0.1, 0.1)
        # Uniform on the disk |goal| < 0.2: radius 0.2 * sqrt(u), uniform angle.
        radius = 0.2 * jnp.sqrt(jax.random.uniform(key_radius, (), jnp.float32))
        angle = jax.random.uniform(key_angle, (), jnp.float32, 0.0, 2.0 * jnp.pi)
        goal = radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        qpos = qpos.at[-2:].set(goal)
        qvel = self.init_qvel.astype(np.float32) + jax.random.uniform(key_qvel, (nv,), jnp.float32, -0.005, 0.005)
        return qpos, qvel.at[-2:].set(0.0)

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        return {"reward_dist": zero, "reward_ctrl": zero}

    def _to_target(self, d: Any) -> Any:
        return d.xpos[..., self._fingertip_id, :] - d.xpos[..., self._target_id, :]

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        reward_dist = -xp.linalg.norm(self._to_target(after), axis=-1) * self._reward_dist_weight
        reward_ctrl = -xp.sum(xp.square(action), axis=-1) * self._reward_control_weight
        reward = reward_dist + reward_ctrl
        return reward, self.no_termination(after, xp), {"reward_dist": reward_dist, "reward_ctrl": reward_ctrl}

    def observe(self, d: Any, xp: Any) -> Any:
        theta = d.qpos[..., :2]
        parts = [xp.cos(theta), xp.sin(theta), d.qpos[..., 2:], d.qvel[..., :2], self._to_target(d)[..., :2]]
        return xp.concatenate(parts, axis=-1)
