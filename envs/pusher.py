"""Pusher: Gymnasium's ``Pusher-v5``, on either physics backend.

Same model file (``pusher_v5.xml``: v5's, with the object's cylinder denser and its
sphere removed; Euler, timestep 0.01), frame skip 5, observation ``qpos[:7] ++ qvel[:7]
++ tips_arm ++ object ++ goal`` (23 dims: the arm's seven joints and the three bodies'
positions, ``xpos``), reward ``reward_dist + reward_ctrl + reward_near``: the object's
distance from the goal, the squared action and the fingertip's distance from the object,
each weighted; no termination. An episode starts with the arm at rest (velocity noise
uniform on [-0.005, 0.005]), the goal at the origin and the object uniform on
``[-0.3, 0] x [-0.2, 0.2]`` but more than 0.17 from the goal: Gymnasium's rejection
sampling, here a ``lax.while_loop`` of the same draws, so the law is the same. The
native backend runs the file's solver (Newton 20 / 50) and is Gymnasium's step exactly;
MJX runs Newton with 4 / 8 (line-search) iterations, in float32.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs.mujoco import MujocoEnv

#: Where the object may start: x in OBJECT_X, y in OBJECT_Y, more than MIN_GOAL_DISTANCE from the goal.
OBJECT_X = (-0.3, 0.0)
OBJECT_Y = (-0.2, 0.2)
MIN_GOAL_DISTANCE = 0.17


class Pusher(MujocoEnv):
    """Push a cylinder to a goal with a seven-joint arm."""

    episode_length: int = 100
    fields = ("xpos",)

    def __init__(
        self,
        xml_file: str = "pusher_v5.xml",
        frame_skip: int = 5,
        reward_near_weight: float = 0.5,
        reward_dist_weight: float = 1.0,
        reward_control_weight: float = 0.1,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._reward_near_weight = reward_near_weight
        self._reward_dist_weight = reward_dist_weight
        self._reward_control_weight = reward_control_weight
        self._tips_arm = self.body_id("tips_arm")
        self._object = self.body_id("object")
        self._goal = self.body_id("goal")

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        key_object, key_qvel = jax.random.split(key)
        goal = jnp.zeros(2, jnp.float32)

        def draw(carry):
            key, _ = carry
            key, key_x, key_y = jax.random.split(key, 3)
            x = jax.random.uniform(key_x, (), jnp.float32, *OBJECT_X)
            y = jax.random.uniform(key_y, (), jnp.float32, *OBJECT_Y)
            return key, jnp.stack([x, y])

        too_close = lambda carry: jnp.linalg.norm(carry[1] - goal) <= MIN_GOAL_DISTANCE  # noqa: E731
        _, cylinder = jax.lax.while_loop(too_close, draw, draw((key_object, goal)))
        qpos = jnp.asarray(self.init_qpos, jnp.float32).at[-4:-2].set(cylinder).at[-2:].set(goal)
        nv = self.mj_model.nv
        qvel = self.init_qvel.astype(np.float32) + jax.random.uniform(key_qvel, (nv,), jnp.float32, -0.005, 0.005)
        return qpos, qvel.at[-4:].set(0.0)

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        return {"reward_dist": zero, "reward_ctrl": zero, "reward_near": zero}

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        obj = after.xpos[..., self._object, :]
        vec_1 = obj - after.xpos[..., self._tips_arm, :]
        vec_2 = obj - after.xpos[..., self._goal, :]
        reward_near = -xp.linalg.norm(vec_1, axis=-1) * self._reward_near_weight
        reward_dist = -xp.linalg.norm(vec_2, axis=-1) * self._reward_dist_weight
        reward_ctrl = -xp.sum(xp.square(action), axis=-1) * self._reward_control_weight
        reward = reward_dist + reward_ctrl + reward_near
        metrics = {"reward_dist": reward_dist, "reward_ctrl": reward_ctrl, "reward_near": reward_near}
        return reward, self.no_termination(after, xp), metrics

    def observe(self, d: Any, xp: Any) -> Any:
        bodies = [d.xpos[..., b, :] for b in (self._tips_arm, self._object, self._goal)]
        return xp.concatenate([d.qpos[..., :7], d.qvel[..., :7], *bodies], axis=-1)
