"""Reacher: MJX version of Gymnasium's ``Reacher-v5``.

Same model file (``reacher.xml``, RK4), frame skip 2, observation
``cos(q) ++ sin(q) ++ goal ++ qdot ++ (fingertip - target)[:2]`` (10 dims),
reward ``-reward_dist_weight * |fingertip - target| - reward_control_weight *
|action|^2``, no termination. The goal is uniform on the disk of radius 0.2,
the same distribution as Gymnasium's rejection sampling, drawn in closed form.
Known difference: the constraint solver is set explicitly, Newton with 2 / 4
(line-search) iterations by default against the file's 100 / 50 (the same steps
to 1e-6, 2x faster; README, Solver settings), and computed in float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import State
from envs.mujoco import MjxEnv, mjx


class Reacher(MjxEnv):
    """Move a two-link arm's fingertip to a random target."""

    episode_length: int = 50

    def __init__(
        self,
        xml_file: str = "reacher.xml",
        frame_skip: int = 2,
        reward_dist_weight: float = 1.0,
        reward_control_weight: float = 1.0,
        *,
        solver: str = "newton",
        iterations: int = 2,
        ls_iterations: int = 4,
    ) -> None:
        super().__init__(xml_file, frame_skip, solver=solver, iterations=iterations, ls_iterations=ls_iterations)
        self._reward_dist_weight = reward_dist_weight
        self._reward_control_weight = reward_control_weight
        self._fingertip_id = self._body_id("fingertip")
        self._target_id = self._body_id("target")

    def _reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        key_qpos, key_radius, key_angle, key_qvel = jax.random.split(key, 4)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self.init_qpos + jax.random.uniform(key_qpos, (nq,), jnp.float32, -0.1, 0.1)
        # Uniform on the disk |goal| < 0.2: radius 0.2 * sqrt(u), uniform angle.
        radius = 0.2 * jnp.sqrt(jax.random.uniform(key_radius, (), jnp.float32))
        angle = jax.random.uniform(key_angle, (), jnp.float32, 0.0, 2.0 * jnp.pi)
        goal = radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
        qpos = qpos.at[-2:].set(goal)
        qvel = self.init_qvel + jax.random.uniform(key_qvel, (nv,), jnp.float32, -0.005, 0.005)
        return qpos, qvel.at[-2:].set(0.0)

    def _reset_metrics(self, data: mjx.Data) -> dict[str, jax.Array]:
        zero = jnp.zeros((), jnp.float32)
        return {"reward_dist": zero, "reward_ctrl": zero}

    def step(self, state: State, action: jax.Array) -> State:
        data = self._step_physics(state.physics, action)
        vec = data.xpos[self._fingertip_id] - data.xpos[self._target_id]
        reward_dist = -jnp.linalg.norm(vec) * self._reward_dist_weight
        reward_ctrl = -jnp.sum(jnp.square(action)) * self._reward_control_weight
        reward = reward_dist + reward_ctrl
        metrics = {"reward_dist": reward_dist, "reward_ctrl": reward_ctrl}
        return state.replace(
            physics=data,
            obs=self._get_obs(data),
            reward=reward.astype(jnp.float32),
            terminated=jnp.zeros((), bool),
            metrics=metrics,
        )

    def _get_obs(self, data: mjx.Data) -> jax.Array:
        theta = data.qpos[:2]
        to_target = data.xpos[self._fingertip_id] - data.xpos[self._target_id]
        return jnp.concatenate([jnp.cos(theta), jnp.sin(theta), data.qpos[2:], data.qvel[:2], to_target[:2]]).astype(
            jnp.float32
        )
