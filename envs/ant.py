"""Ant: Gymnasium's ``Ant-v5``, on either physics backend.

Same model file (``ant.xml``, RK4, timestep 0.01), frame skip 5, observation ``qpos[2:] ++
qvel ++ clip(cfrc_ext[1:], contact_force_range)`` (105 dims; 27 with
``include_cfrc_ext_in_observation=False``; zeros for ``cfrc_ext`` at reset, as in Gymnasium),
reward ``forward + healthy - ctrl - contact`` (the main body's x velocity, from ``xpos``; the
contact cost, always in the reward, from the clipped ``cfrc_ext``), termination when unhealthy
(the torso's z outside ``healthy_z_range``, inclusive, or a non-finite state), reset noise
uniform on qpos and Gaussian on qvel. The native backend runs the file's solver (Newton 100 /
50, pyramidal cones) and is Gymnasium's step exactly. MJX runs Newton 10 / 20, in float32, and
orients each contact's friction pyramid otherwise than the C engine (its tangent directions:
the C engine turns them with the capsule's axis, MJX takes them from the floor's normal), so
with pyramidal cones the feet's friction differs and the engines part (docs/TASKS.md); with
``cone="elliptic"`` on both they agree as on the other tasks (``tests/test_fidelity.py``).
"""

from __future__ import annotations

from typing import Any

import jax

from envs.mujoco import MujocoEnv


class Ant(MujocoEnv):
    """Walk forward on four legs without flipping over."""

    episode_length: int = 1000
    #: Newton 4 / 8 leaves the feet's frictional contacts unconverged; 10 / 20 converges them
    #: (docs/BENCHMARKS.md#mjx-solver-settings-speed-and-fidelity).
    mjx_solver = ("newton", 10, 20)
    fields = ("xpos", "cfrc_ext")
    fields_before = ("xpos",)

    def __init__(
        self,
        xml_file: str = "ant.xml",
        frame_skip: int = 5,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 0.5,
        contact_cost_weight: float = 5e-4,
        healthy_reward: float = 1.0,
        main_body: int | str = 1,
        terminate_when_unhealthy: bool = True,
        healthy_z_range: tuple[float, float] = (0.2, 1.0),
        contact_force_range: tuple[float, float] = (-1.0, 1.0),
        reset_noise_scale: float = 0.1,
        exclude_current_positions_from_observation: bool = True,
        include_cfrc_ext_in_observation: bool = True,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._contact_cost_weight = contact_cost_weight
        self._healthy_reward = healthy_reward
        self._main_body = self.body_id(main_body) if isinstance(main_body, str) else int(main_body)
        if not 0 <= self._main_body < self.mj_model.nbody:
            raise ValueError(f"main_body={main_body!r} is not a body of {xml_file} (it has {self.mj_model.nbody})")
        self._terminate_when_unhealthy = terminate_when_unhealthy
        self._healthy_z_range = healthy_z_range
        self._contact_force_range = contact_force_range
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = exclude_current_positions_from_observation
        self._include_cfrc_ext_in_observation = include_cfrc_ext_in_observation

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.uniform_noise(key, self._reset_noise_scale, qvel_normal=True)

    def _contact_forces(self, d: Any, xp: Any) -> Any:
        min_value, max_value = self._contact_force_range
        return xp.clip(d.cfrc_ext, min_value, max_value)

    @staticmethod
    def _position_info(d: Any, xp: Any) -> dict[str, Any]:
        return {
            "x_position": d.qpos[..., 0],
            "y_position": d.qpos[..., 1],
            "distance_from_origin": xp.linalg.norm(d.qpos[..., 0:2], axis=-1),
        }

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        terms = ("x_velocity", "y_velocity", "reward_forward", "reward_ctrl", "reward_contact", "reward_survive")
        return {**self._position_info(d, xp), **{k: zero for k in terms}}

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        body = self._main_body
        xy_velocity = (after.xpos[..., body, :2] - before.xpos[..., body, :2]) / self.dt
        x_velocity = xy_velocity[..., 0]
        state = xp.concatenate([after.qpos, after.qvel], axis=-1)
        min_z, max_z = self._healthy_z_range
        z = after.qpos[..., 2]
        is_healthy = xp.all(xp.isfinite(state), axis=-1) & (min_z <= z) & (z <= max_z)
        forward_reward = x_velocity * self._forward_reward_weight
        healthy_reward = xp.where(is_healthy, self._healthy_reward, 0.0)
        rewards = forward_reward + healthy_reward
        ctrl_cost = self._ctrl_cost_weight * xp.sum(xp.square(action), axis=-1)
        forces = self._contact_forces(after, xp)
        contact_cost = self._contact_cost_weight * xp.sum(xp.square(forces), axis=(-2, -1))
        costs = ctrl_cost + contact_cost
        reward = rewards - costs
        terminated = xp.logical_and(xp.logical_not(is_healthy), self._terminate_when_unhealthy)
        metrics = {
            **self._position_info(after, xp),
            "x_velocity": x_velocity,
            "y_velocity": xy_velocity[..., 1],
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
            "reward_contact": -contact_cost,
            "reward_survive": healthy_reward,
        }
        return reward, terminated, metrics

    def observe(self, d: Any, xp: Any) -> Any:
        qpos = d.qpos[..., 2:] if self._exclude_current_positions_from_observation else d.qpos
        parts = [qpos, d.qvel]
        if self._include_cfrc_ext_in_observation:
            forces = self._contact_forces(d, xp)[..., 1:, :]
            parts.append(xp.reshape(forces, forces.shape[:-2] + (-1,)))
        return xp.concatenate(parts, axis=-1)
