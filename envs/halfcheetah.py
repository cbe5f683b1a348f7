"""HalfCheetah: MJX version of Gymnasium's ``HalfCheetah-v5``.

Same model file (``half_cheetah.xml``), frame skip 5, observation
``qpos[1:] ++ qvel`` (17 dims), reward ``forward_reward_weight * x_velocity -
ctrl_cost_weight * |action|^2``, no termination, reset noise uniform on qpos
and Gaussian on qvel. Known difference: the constraint solver is set
explicitly, Newton with 4 / 8 (line-search) iterations by default against the file's
100 / 50 (the same steps to 1.4e-4, 4x faster; README, Solver settings), and
computed in float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import State
from envs.mujoco import MjxEnv, mjx


class HalfCheetah(MjxEnv):
    """Run forward as fast as possible on a planar cheetah."""

    episode_length: int = 1000
    #: The reset observation and metrics read only qpos and qvel (see ``MjxEnv``).
    reset_forward: bool = False

    def __init__(
        self,
        xml_file: str = "half_cheetah.xml",
        frame_skip: int = 5,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        reset_noise_scale: float = 0.1,
        exclude_current_positions_from_observation: bool = True,
        *,
        solver: str = "newton",
        iterations: int = 4,
        ls_iterations: int = 8,
    ) -> None:
        super().__init__(xml_file, frame_skip, solver=solver, iterations=iterations, ls_iterations=ls_iterations)
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = exclude_current_positions_from_observation

    def _reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        key_qpos, key_qvel = jax.random.split(key)
        scale = self._reset_noise_scale
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self.init_qpos + jax.random.uniform(key_qpos, (nq,), jnp.float32, -scale, scale)
        qvel = self.init_qvel + scale * jax.random.normal(key_qvel, (nv,), jnp.float32)
        return qpos, qvel

    def _reset_metrics(self, data: mjx.Data) -> dict[str, jax.Array]:
        zero = jnp.zeros((), jnp.float32)
        return {"x_position": data.qpos[0], "x_velocity": zero, "reward_forward": zero, "reward_ctrl": zero}

    def step(self, state: State, action: jax.Array) -> State:
        data0 = state.physics
        data = self._step_physics(data0, action)
        x_velocity = (data.qpos[0] - data0.qpos[0]) / self.dt
        forward_reward = self._forward_reward_weight * x_velocity
        ctrl_cost = self._ctrl_cost_weight * jnp.sum(jnp.square(action))
        reward = forward_reward - ctrl_cost
        metrics = {
            "x_position": data.qpos[0],
            "x_velocity": x_velocity,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
        }
        return state.replace(
            physics=data,
            obs=self._get_obs(data),
            reward=reward.astype(jnp.float32),
            terminated=jnp.zeros((), bool),
            metrics=metrics,
        )

    def _get_obs(self, data: mjx.Data) -> jax.Array:
        qpos = data.qpos[1:] if self._exclude_current_positions_from_observation else data.qpos
        return jnp.concatenate([qpos, data.qvel]).astype(jnp.float32)
