"""Humanoid and HumanoidStandup: Gymnasium's ``Humanoid-v5`` and
``HumanoidStandup-v5``, on either physics backend.

Same model files (``humanoid.xml``, ``humanoidstandup.xml``, RK4), frame skip 5, the v5
observation (348 dims by default): ``qpos[2:] ++ qvel ++ cinert[1:] ++ cvel[1:] ++
qfrc_actuator[6:] ++ cfrc_ext[1:]``, with zeros for ``cfrc_ext`` at reset, as in Gymnasium.
The native backend runs the files' own solver (PGS, 50 iterations) and is Gymnasium's step
exactly. MJX does not implement PGS, so it runs Newton with 4 / 8 (line-search) iterations
for Humanoid, 10 / 20 for HumanoidStandup, whose many floor contacts need more
(docs/BENCHMARKS.md#mjx-solver-settings-speed-and-fidelity), in float32; contact forces, hence
``cfrc_ext`` and the contact/impact cost, depend on the solver and differ most there.
Gymnasium's HumanoidStandup code ignores ``uph_cost_weight``; here it scales ``reward_linup``
(identical at the default 1). The vector info entries ``tendon_length``/``tendon_velocity``
are not reported.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from envs.mujoco import MujocoEnv


class _HumanoidBase(MujocoEnv):
    """Observation and reset shared by the two humanoid tasks."""

    episode_length: int = 1000
    fields = ("xipos", "cinert", "cvel", "qfrc_actuator", "cfrc_ext")

    def __init__(
        self,
        xml_file: str,
        frame_skip: int,
        reset_noise_scale: float,
        exclude_current_positions_from_observation: bool,
        include_cinert_in_observation: bool,
        include_cvel_in_observation: bool,
        include_qfrc_actuator_in_observation: bool,
        include_cfrc_ext_in_observation: bool,
        **physics: Any,
    ) -> None:
        super().__init__(xml_file, frame_skip, **physics)
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = exclude_current_positions_from_observation
        self._include_cinert_in_observation = include_cinert_in_observation
        self._include_cvel_in_observation = include_cvel_in_observation
        self._include_qfrc_actuator_in_observation = include_qfrc_actuator_in_observation
        self._include_cfrc_ext_in_observation = include_cfrc_ext_in_observation
        self._body_mass = self.mj_model.body_mass.copy()  # float64, as Gymnasium's

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.uniform_noise(key, self._reset_noise_scale)

    def _mass_center(self, d: Any, xp: Any) -> Any:
        """x, y of the center of mass (from ``xipos``, as Gymnasium)."""
        return (xp.einsum("b,...bj->...j", self._body_mass, d.xipos) / self._body_mass.sum())[..., 0:2]

    def observe(self, d: Any, xp: Any) -> Any:
        batch = d.qpos.shape[:-1]
        flat = lambda x: xp.reshape(x, batch + (-1,))  # noqa: E731
        qpos = d.qpos[..., 2:] if self._exclude_current_positions_from_observation else d.qpos
        parts = [qpos, d.qvel]
        if self._include_cinert_in_observation:
            parts.append(flat(d.cinert[..., 1:, :]))
        if self._include_cvel_in_observation:
            parts.append(flat(d.cvel[..., 1:, :]))
        if self._include_qfrc_actuator_in_observation:
            parts.append(d.qfrc_actuator[..., 6:])
        if self._include_cfrc_ext_in_observation:
            parts.append(flat(d.cfrc_ext[..., 1:, :]))
        return xp.concatenate(parts, axis=-1)

    @staticmethod
    def _square_sum(x: Any, xp: Any, dims: int) -> Any:
        """``sum(x**2)`` over the last ``dims`` axes."""
        return xp.sum(xp.square(x), axis=tuple(range(-dims, 0)))


class Humanoid(_HumanoidBase):
    """Walk forward as fast as possible without falling (``Humanoid-v5``)."""

    fields_before = ("xipos",)

    def __init__(
        self,
        xml_file: str = "humanoid.xml",
        frame_skip: int = 5,
        forward_reward_weight: float = 1.25,
        ctrl_cost_weight: float = 0.1,
        contact_cost_weight: float = 5e-7,
        contact_cost_range: tuple[float, float] = (-np.inf, 10.0),
        healthy_reward: float = 5.0,
        terminate_when_unhealthy: bool = True,
        healthy_z_range: tuple[float, float] = (1.0, 2.0),
        reset_noise_scale: float = 1e-2,
        exclude_current_positions_from_observation: bool = True,
        include_cinert_in_observation: bool = True,
        include_cvel_in_observation: bool = True,
        include_qfrc_actuator_in_observation: bool = True,
        include_cfrc_ext_in_observation: bool = True,
        **physics: Any,
    ) -> None:
        super().__init__(
            xml_file,
            frame_skip,
            reset_noise_scale,
            exclude_current_positions_from_observation,
            include_cinert_in_observation,
            include_cvel_in_observation,
            include_qfrc_actuator_in_observation,
            include_cfrc_ext_in_observation,
            **physics,
        )
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._contact_cost_weight = contact_cost_weight
        self._contact_cost_range = contact_cost_range
        self._healthy_reward = healthy_reward
        self._terminate_when_unhealthy = terminate_when_unhealthy
        self._healthy_z_range = healthy_z_range

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        return {
            **self._position_info(d, xp),
            "x_velocity": zero,
            "y_velocity": zero,
            "reward_survive": zero,
            "reward_forward": zero,
            "reward_ctrl": zero,
            "reward_contact": zero,
        }

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        xy_velocity = (self._mass_center(after, xp) - self._mass_center(before, xp)) / self.dt
        min_z, max_z = self._healthy_z_range
        is_healthy = (min_z < after.qpos[..., 2]) & (after.qpos[..., 2] < max_z)
        forward_reward = self._forward_reward_weight * xy_velocity[..., 0]
        healthy_reward = xp.where(is_healthy, self._healthy_reward, 0.0)
        rewards = forward_reward + healthy_reward
        ctrl_cost = self._ctrl_cost_weight * self._square_sum(after.ctrl, xp, 1)
        min_cost, max_cost = self._contact_cost_range
        contact_cost = xp.clip(self._contact_cost_weight * self._square_sum(after.cfrc_ext, xp, 2), min_cost, max_cost)
        costs = ctrl_cost + contact_cost
        reward = rewards - costs
        terminated = xp.logical_and(xp.logical_not(is_healthy), self._terminate_when_unhealthy)
        metrics = {
            **self._position_info(after, xp),
            "x_velocity": xy_velocity[..., 0],
            "y_velocity": xy_velocity[..., 1],
            "reward_survive": healthy_reward,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
            "reward_contact": -contact_cost,
        }
        return reward, terminated, metrics

    @staticmethod
    def _position_info(d: Any, xp: Any) -> dict[str, Any]:
        return {
            "x_position": d.qpos[..., 0],
            "y_position": d.qpos[..., 1],
            "distance_from_origin": xp.linalg.norm(d.qpos[..., 0:2], axis=-1),
        }


class HumanoidStandup(_HumanoidBase):
    """Stand up from lying on the ground (``HumanoidStandup-v5``)."""

    mjx_solver = ("newton", 10, 20)

    def __init__(
        self,
        xml_file: str = "humanoidstandup.xml",
        frame_skip: int = 5,
        uph_cost_weight: float = 1.0,
        ctrl_cost_weight: float = 0.1,
        impact_cost_weight: float = 5e-7,
        impact_cost_range: tuple[float, float] = (-np.inf, 10.0),
        reset_noise_scale: float = 1e-2,
        exclude_current_positions_from_observation: bool = True,
        include_cinert_in_observation: bool = True,
        include_cvel_in_observation: bool = True,
        include_qfrc_actuator_in_observation: bool = True,
        include_cfrc_ext_in_observation: bool = True,
        **physics: Any,
    ) -> None:
        super().__init__(
            xml_file,
            frame_skip,
            reset_noise_scale,
            exclude_current_positions_from_observation,
            include_cinert_in_observation,
            include_cvel_in_observation,
            include_qfrc_actuator_in_observation,
            include_cfrc_ext_in_observation,
            **physics,
        )
        self._uph_cost_weight = uph_cost_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._impact_cost_weight = impact_cost_weight
        self._impact_cost_range = impact_cost_range

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        zero = xp.zeros_like(d.qpos[..., 0])
        return {**self._position_info(d), "reward_linup": zero, "reward_quadctrl": zero, "reward_impact": zero}

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        # Gymnasium's code divides by the physics timestep (not dt, as its docs
        # say) and ignores uph_cost_weight; the weight is applied here (1 = same).
        uph_cost = self._uph_cost_weight * (after.qpos[..., 2] - 0) / float(self.mj_model.opt.timestep)
        quad_ctrl_cost = self._ctrl_cost_weight * self._square_sum(after.ctrl, xp, 1)
        min_cost, max_cost = self._impact_cost_range
        quad_impact_cost = xp.clip(
            self._impact_cost_weight * self._square_sum(after.cfrc_ext, xp, 2), min_cost, max_cost
        )
        reward = uph_cost - quad_ctrl_cost - quad_impact_cost + 1
        metrics = {
            **self._position_info(after),
            "reward_linup": uph_cost,
            "reward_quadctrl": -quad_ctrl_cost,
            "reward_impact": -quad_impact_cost,
        }
        return reward, self.no_termination(after, xp), metrics

    def _position_info(self, d: Any) -> dict[str, Any]:
        return {
            "x_position": d.qpos[..., 0],
            "y_position": d.qpos[..., 1],
            "z_distance_from_origin": d.qpos[..., 2] - self.init_qpos[2],
        }
