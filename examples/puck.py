"""An example of a task of one's own: push a puck to a target on a table.

Nothing here is part of the package. Train it from the command line by its path::

    python -m ppo_jax.train --env examples/puck.py:Puck --backend native --total-timesteps 300000

or from Python, registered under a name of your choice::

    import envs, ppo_jax
    from puck import Puck                      # this file, on sys.path
    envs.register("puck", Puck)
    ppo_jax.train(ppo_jax.TrainConfig(env="puck", backend="mjx", total_timesteps=300_000))

docs/TASKS.md walks through it. The model (``puck.xml``, beside this file) is a puck that two
force motors push across a table with viscous damping, and a target marker on two slide joints
that nothing moves once a reset has placed it. Observation: the puck's position and velocity
and the vector from the puck to the target (6 numbers); reward: minus the distance to the target
and a small control cost; the episode terminates if the puck leaves the table (|x| or |y| > 1).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp

from envs.mujoco import MujocoEnv

XML = os.path.join(os.path.dirname(os.path.abspath(__file__)), "puck.xml")


class Puck(MujocoEnv):
    """Push a puck to a random target without pushing it off the table."""

    episode_length: int = 200  # 10 s at frame_skip 5 x timestep 0.01
    fields = ("xpos",)  # the bodies' positions, read by the observation and the reward
    reset_forward: bool = True  # the reset observation reads xpos, so MJX computes it at reset

    def __init__(
        self,
        xml_file: str = XML,
        frame_skip: int = 5,
        ctrl_cost_weight: float = 0.01,
        table_half_width: float = 1.0,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._ctrl_cost_weight = ctrl_cost_weight
        self._half_width = table_half_width
        self._puck = self.body_id("puck")
        self._target = self.body_id("target")

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        key_puck, key_target = jax.random.split(key)
        puck = jax.random.uniform(key_puck, (2,), jnp.float32, -0.5, 0.5)
        target = jax.random.uniform(key_target, (2,), jnp.float32, -0.8, 0.8)
        return jnp.concatenate([puck, target]), jnp.zeros(self.mj_model.nv, jnp.float32)

    def _to_target(self, d: Any) -> Any:
        return (d.xpos[..., self._target, :] - d.xpos[..., self._puck, :])[..., :2]

    def observe(self, d: Any, xp: Any) -> Any:
        return xp.concatenate([d.qpos[..., :2], d.qvel[..., :2], self._to_target(d)], axis=-1)

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        return {"distance": xp.linalg.norm(self._to_target(d), axis=-1), "reward_dist": zero, "reward_ctrl": zero}

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        distance = xp.linalg.norm(self._to_target(after), axis=-1)
        reward_ctrl = -self._ctrl_cost_weight * xp.sum(xp.square(action), axis=-1)
        reward = -distance + reward_ctrl
        off_table = xp.any(xp.abs(after.qpos[..., :2]) > self._half_width, axis=-1)
        return reward, off_table, {"distance": distance, "reward_dist": -distance, "reward_ctrl": reward_ctrl}
