"""Humanoid and HumanoidStandup: MJX versions of Gymnasium's ``Humanoid-v5``
and ``HumanoidStandup-v5``.

Same model files (``humanoid.xml``, ``humanoidstandup.xml``, RK4), frame skip
5, the v5 observation (348 dims by default): ``qpos[2:] ++ qvel ++
cinert[1:] ++ cvel[1:] ++ qfrc_actuator[6:] ++ cfrc_ext[1:]``. As in
Gymnasium, ``cfrc_ext`` is computed (``rne_postconstraint``) after every step
but not at reset, so the reset observation has zeros there.

Known differences: the files ask for PGS with 50 iterations, which MJX does
not implement, so the solver is set explicitly: Newton with 4 / 8 (line-search)
iterations for Humanoid, 10 / 20 for HumanoidStandup, whose many floor contacts
need more (README, Solver settings). Contact forces, hence ``cfrc_ext`` and the
contact/impact cost, depend on the solver and differ most from Gymnasium's.
Everything is float32.
Gymnasium's HumanoidStandup code ignores ``uph_cost_weight``; here it scales
``reward_linup`` (identical at the default 1). The
vector info entries ``tendon_length``/``tendon_velocity`` are not reported.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import State
from envs.mujoco import MjxEnv, mjx


class _HumanoidBase(MjxEnv):
    """Observation and reset shared by the two humanoid tasks."""

    episode_length: int = 1000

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
        *,
        solver: str,
        iterations: int,
        ls_iterations: int,
    ) -> None:
        super().__init__(xml_file, frame_skip, solver=solver, iterations=iterations, ls_iterations=ls_iterations)
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = exclude_current_positions_from_observation
        self._include_cinert_in_observation = include_cinert_in_observation
        self._include_cvel_in_observation = include_cvel_in_observation
        self._include_qfrc_actuator_in_observation = include_qfrc_actuator_in_observation
        self._include_cfrc_ext_in_observation = include_cfrc_ext_in_observation
        mass = self.mj_model.body_mass.astype(np.float32)
        self._body_mass = mass
        self._total_mass = float(mass.sum())

    def _reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self._uniform_noise(key, self._reset_noise_scale)

    def _step_physics(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        data = super()._step_physics(data, action)
        return self._rne_postconstraint(data)

    def _mass_center(self, data: mjx.Data) -> jax.Array:
        """x, y of the center of mass (from ``xipos``, as Gymnasium)."""
        return (self._body_mass @ data.xipos)[:2] / self._total_mass

    def _get_obs(self, data: mjx.Data) -> jax.Array:
        qpos = data.qpos[2:] if self._exclude_current_positions_from_observation else data.qpos
        parts = [qpos, data.qvel]
        if self._include_cinert_in_observation:
            parts.append(data.cinert[1:].ravel())
        if self._include_cvel_in_observation:
            parts.append(data.cvel[1:].ravel())
        if self._include_qfrc_actuator_in_observation:
            parts.append(data.qfrc_actuator[6:])
        if self._include_cfrc_ext_in_observation:
            parts.append(data.cfrc_ext[1:].ravel())
        return jnp.concatenate(parts).astype(jnp.float32)


class Humanoid(_HumanoidBase):
    """Walk forward as fast as possible without falling (``Humanoid-v5``)."""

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
        *,
        solver: str = "newton",
        iterations: int = 4,
        ls_iterations: int = 8,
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
            solver=solver,
            iterations=iterations,
            ls_iterations=ls_iterations,
        )
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._contact_cost_weight = contact_cost_weight
        self._contact_cost_range = contact_cost_range
        self._healthy_reward = healthy_reward
        self._terminate_when_unhealthy = terminate_when_unhealthy
        self._healthy_z_range = healthy_z_range

    def _reset_metrics(self, data: mjx.Data) -> dict[str, jax.Array]:
        zero = jnp.zeros((), jnp.float32)
        return {
            **self._position_info(data),
            "x_velocity": zero,
            "y_velocity": zero,
            "reward_survive": zero,
            "reward_forward": zero,
            "reward_ctrl": zero,
            "reward_contact": zero,
        }

    def step(self, state: State, action: jax.Array) -> State:
        data0 = state.physics
        data = self._step_physics(data0, action)
        xy_velocity = (self._mass_center(data) - self._mass_center(data0)) / self.dt
        min_z, max_z = self._healthy_z_range
        is_healthy = (min_z < data.qpos[2]) & (data.qpos[2] < max_z)
        forward_reward = self._forward_reward_weight * xy_velocity[0]
        healthy_reward = is_healthy.astype(jnp.float32) * self._healthy_reward
        ctrl_cost = self._ctrl_cost_weight * jnp.sum(jnp.square(data.ctrl))
        min_cost, max_cost = self._contact_cost_range
        contact_cost = jnp.clip(self._contact_cost_weight * jnp.sum(jnp.square(data.cfrc_ext)), min_cost, max_cost)
        reward = forward_reward + healthy_reward - ctrl_cost - contact_cost
        terminated = jnp.logical_and(jnp.logical_not(is_healthy), self._terminate_when_unhealthy)
        metrics = {
            **self._position_info(data),
            "x_velocity": xy_velocity[0],
            "y_velocity": xy_velocity[1],
            "reward_survive": healthy_reward,
            "reward_forward": forward_reward,
            "reward_ctrl": -ctrl_cost,
            "reward_contact": -contact_cost,
        }
        return state.replace(
            physics=data,
            obs=self._get_obs(data),
            reward=reward.astype(jnp.float32),
            terminated=terminated,
            metrics=metrics,
        )

    @staticmethod
    def _position_info(data: mjx.Data) -> dict[str, jax.Array]:
        return {
            "x_position": data.qpos[0],
            "y_position": data.qpos[1],
            "distance_from_origin": jnp.linalg.norm(data.qpos[0:2]),
        }


class HumanoidStandup(_HumanoidBase):
    """Stand up from lying on the ground (``HumanoidStandup-v5``)."""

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
        *,
        solver: str = "newton",
        iterations: int = 10,
        ls_iterations: int = 20,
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
            solver=solver,
            iterations=iterations,
            ls_iterations=ls_iterations,
        )
        self._uph_cost_weight = uph_cost_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._impact_cost_weight = impact_cost_weight
        self._impact_cost_range = impact_cost_range

    def _reset_metrics(self, data: mjx.Data) -> dict[str, jax.Array]:
        zero = jnp.zeros((), jnp.float32)
        return {**self._position_info(data), "reward_linup": zero, "reward_quadctrl": zero, "reward_impact": zero}

    def step(self, state: State, action: jax.Array) -> State:
        data = self._step_physics(state.physics, action)
        # Gymnasium's code divides by the physics timestep (not dt, as its docs
        # say) and ignores uph_cost_weight; the weight is applied here (1 = same).
        uph_cost = self._uph_cost_weight * data.qpos[2] / float(self.mj_model.opt.timestep)
        quad_ctrl_cost = self._ctrl_cost_weight * jnp.sum(jnp.square(data.ctrl))
        min_cost, max_cost = self._impact_cost_range
        quad_impact_cost = jnp.clip(self._impact_cost_weight * jnp.sum(jnp.square(data.cfrc_ext)), min_cost, max_cost)
        reward = uph_cost - quad_ctrl_cost - quad_impact_cost + 1.0
        metrics = {
            **self._position_info(data),
            "reward_linup": uph_cost,
            "reward_quadctrl": -quad_ctrl_cost,
            "reward_impact": -quad_impact_cost,
        }
        return state.replace(
            physics=data,
            obs=self._get_obs(data),
            reward=reward.astype(jnp.float32),
            terminated=jnp.zeros((), bool),
            metrics=metrics,
        )

    def _position_info(self, data: mjx.Data) -> dict[str, jax.Array]:
        return {
            "x_position": data.qpos[0],
            "y_position": data.qpos[1],
            "z_distance_from_origin": data.qpos[2] - self.init_qpos[2],
        }
