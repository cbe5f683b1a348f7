"""Base class of the MuJoCo tasks, simulated with MJX.

The models are Gymnasium's own MJCF files, read from the installed
``gymnasium`` package, so nothing is copied. The constraint solver is always
set explicitly: Gymnasium's humanoid files ask for PGS, which MJX does not
implement.

Like MuJoCo's ``mj_step``, ``mjx.step`` integrates *after* computing the
derived quantities (``xpos``, ``cinert``, ``cvel``, ``qfrc_actuator``, ...),
so after a step those are the values of the last substep's start state, just
as in Gymnasium. ``cfrc_ext`` is not filled by ``mjx.step`` (nor by
``mj_step``); Gymnasium calls ``mj_rnePostConstraint`` after every step, so
tasks that observe it call :meth:`MjxEnv._rne_postconstraint`.
"""

from __future__ import annotations

import contextlib
import io
import os

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# MJX prints "Failed to import warp" to stdout when its optional GPU backend is
# absent; the JAX implementation is what runs here, so keep the message out of logs.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from envs.base import Env

_SOLVERS: dict[str, mujoco.mjtSolver] = {
    "newton": mujoco.mjtSolver.mjSOL_NEWTON,
    "cg": mujoco.mjtSolver.mjSOL_CG,
}


def asset_path(xml_file: str) -> str:
    """Path of ``xml_file``: absolute paths as given, else Gymnasium's assets."""
    if os.path.isabs(xml_file):
        return xml_file
    return os.path.join(os.path.dirname(gymnasium.__file__), "envs/mujoco/assets", xml_file)


class MjxEnv(Env):
    """A task simulated by MJX from one of Gymnasium's MJCF files.

    Args:
      xml_file: file name in Gymnasium's ``envs/mujoco/assets`` (or an absolute path).
      frame_skip: physics steps per environment step.
      solver: constraint solver, ``"newton"`` or ``"cg"``.
      iterations: maximum solver iterations.
      ls_iterations: maximum line-search iterations.
    """

    def __init__(
        self,
        xml_file: str,
        frame_skip: int,
        *,
        solver: str,
        iterations: int,
        ls_iterations: int,
    ) -> None:
        if solver not in _SOLVERS:
            raise ValueError(
                f"unknown solver {solver!r}: MJX supports {sorted(_SOLVERS)} (PGS is not implemented in MJX)"
            )
        path = asset_path(xml_file)
        if not os.path.exists(path):
            raise FileNotFoundError(f"MJCF file {path} does not exist")
        mj_model = mujoco.MjModel.from_xml_path(path)
        mj_model.opt.solver = _SOLVERS[solver]
        mj_model.opt.iterations = int(iterations)
        mj_model.opt.ls_iterations = int(ls_iterations)

        self.solver = solver
        self.iterations = int(iterations)
        self.ls_iterations = int(ls_iterations)
        self.mj_model: mujoco.MjModel = mj_model
        self.mjx_model: mjx.Model = mjx.put_model(mj_model)
        self.frame_skip = int(frame_skip)
        self.dt = float(mj_model.opt.timestep) * self.frame_skip
        self.init_qpos: np.ndarray = mj_model.qpos0.astype(np.float32)
        self.init_qvel: np.ndarray = np.zeros(mj_model.nv, np.float32)

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def action_low(self) -> np.ndarray:
        return self.mj_model.actuator_ctrlrange[:, 0].astype(np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return self.mj_model.actuator_ctrlrange[:, 1].astype(np.float32)

    def _body_id(self, name: str) -> int:
        """Index of the body called ``name``."""
        body_id = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body_id < 0:
            raise ValueError(f"no body named {name!r}")
        return int(body_id)

    def _init_physics(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """Fresh data at ``(qpos, qvel)`` with derived quantities (``mj_forward``).

        MJX's kinematics writes normalized quaternions back into ``qpos``;
        ``mj_forward`` does not, so the given ``qpos`` is put back afterwards
        (Gymnasium's reset observation shows the noisy, unnormalized one).
        """
        qpos = jnp.asarray(qpos, jnp.float32)
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=qpos, qvel=jnp.asarray(qvel, jnp.float32))
        data = mjx.forward(self.mjx_model, data)
        return data.replace(qpos=qpos)

    def _step_physics(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """Sets ``ctrl = action`` and runs ``frame_skip`` physics steps."""
        data = data.replace(ctrl=jnp.asarray(action, jnp.float32))
        return jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(self.mjx_model, d), data)

    def _rne_postconstraint(self, data: mjx.Data) -> mjx.Data:
        """Fills ``cacc``, ``cfrc_int`` and ``cfrc_ext`` (``mj_rnePostConstraint``)."""
        return mjx.rne_postconstraint(self.mjx_model, data)
