"""Base class of the MuJoCo tasks, simulated with MJX.

The models are Gymnasium's own MJCF files, read from the installed
``gymnasium`` package, so nothing is copied. The constraint solver is always
set explicitly: Gymnasium's humanoid files ask for PGS, which MJX does not
implement.

Like MuJoCo's ``mj_step``, ``mjx.step`` integrates *after* computing the
derived quantities (``xpos``, ``cinert``, ``cvel``, ``qfrc_actuator``, ...),
so after a step those are not recomputed at the final state: with the Euler
integrator (HalfCheetah) they are the last substep's start state's, with RK4
(Hopper, Reacher, the humanoids) those of the last substep's fourth RK stage,
close to the final state. Both engines do the same, so they match Gymnasium's
(``tests/test_fidelity.py`` compares them). ``cfrc_ext`` is not filled by
``mjx.step`` (nor by ``mj_step``); Gymnasium calls ``mj_rnePostConstraint``
after every step, so tasks that observe it call
:meth:`MjxEnv._rne_postconstraint`.

A task subclass implements ``_reset_qpos_qvel`` (its reset noise),
``_reset_metrics``, ``_get_obs`` and ``step``; :meth:`MjxEnv.reset` and
:meth:`MjxEnv.reset_to` (the state at a given ``qpos``/``qvel``, e.g. a native
MuJoCo state) are built from them.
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

from envs.base import Env, State

SOLVERS: dict[str, mujoco.mjtSolver] = {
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

    #: Whether a reset computes the derived quantities (``mjx.forward``). A task whose
    #: reset observation and metrics read only ``qpos`` and ``qvel`` sets it ``False``:
    #: ``mjx.step`` begins with a forward pass of its own, so the first step from the
    #: reset state is the same either way (``tests/test_mjx.py`` checks it), while the
    #: reset state's derived fields (``xpos``, ``cinert``, ...) stay as ``mjx.make_data``
    #: leaves them (zeros). Skipping it takes a second copy of MJX's forward pass out of
    #: every program that resets, i.e. out of the training chunk: 6.8 s of compiling
    #: on HalfCheetah (one device, 128 envs; docs/BENCHMARKS.md).
    reset_forward: bool = True

    def __init__(
        self,
        xml_file: str,
        frame_skip: int,
        *,
        solver: str,
        iterations: int,
        ls_iterations: int,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(
                f"unknown solver {solver!r}: MJX supports {sorted(SOLVERS)} (PGS is not implemented in MJX)"
            )
        path = asset_path(xml_file)
        if not os.path.exists(path):
            raise FileNotFoundError(f"MJCF file {path} does not exist")
        mj_model = mujoco.MjModel.from_xml_path(path)
        mj_model.opt.solver = SOLVERS[solver]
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
    def max_vmap(self) -> int:
        """Most environments to step in one ``jax.vmap`` (``envs.Batch`` groups larger
        batches with ``lax.map``; XLA:CPU gains nothing from wider vmaps anyway).

        From about ``4e5 / nv**3`` environments per call, jaxlib's batched LAPACK
        Cholesky (MJX's Newton solver factors an ``nv x nv`` matrix per environment)
        splits the batch over XLA's CPU thread pool and waits for it; when every pool
        thread is running a device's program and waits the same way (one PJRT thread
        per device, ``PJRT_NPROC=1``), the process hangs. Measured on two host devices:
        HalfCheetah (nv 9) ran with 512 per call and hung with 1024; Humanoid (nv 23)
        ran with 32 and hung with 256.
        """
        nv = int(self.mj_model.nv)
        return max(1, min(1024, 400_000 // nv**3))

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def action_low(self) -> np.ndarray:
        return self.mj_model.actuator_ctrlrange[:, 0].astype(np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return self.mj_model.actuator_ctrlrange[:, 1].astype(np.float32)

    def reset(self, key: jax.Array) -> State:
        key, key_physics = jax.random.split(key)
        qpos, qvel = self._reset_qpos_qvel(key_physics)
        return self.reset_to(qpos, qvel, key=key)

    def reset_to(
        self,
        qpos: jax.Array,
        qvel: jax.Array,
        qacc_warmstart: jax.Array | None = None,
        key: jax.Array | None = None,
    ) -> State:
        """The state a reset to ``(qpos, qvel)`` gives: physics (with derived quantities
        where :attr:`reset_forward`), the reset observation and metrics, zero reward, not
        terminated.

        Args:
          qpos: float[nq] positions (for the Reacher, the goal is its last two).
          qvel: float[nv] velocities.
          qacc_warmstart: float[nv] the constraint solver's warm start, i.e. the
            previous step's ``qacc``; zeros (as after a reset) when ``None``. Give it to
            continue from a mid-episode MuJoCo state exactly.
          key: the state's PRNG key for later resets (``PRNGKey(0)`` when ``None``).
        """
        data = self._init_physics(qpos, qvel)
        if qacc_warmstart is not None:
            data = data.replace(qacc_warmstart=jnp.asarray(qacc_warmstart, jnp.float32))
        key = jax.random.PRNGKey(0) if key is None else key
        zero = jnp.zeros((), jnp.float32)
        return State(data, self._get_obs(data), zero, jnp.zeros((), bool), self._reset_metrics(data), key)

    def _reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The task's random initial ``(qpos, qvel)`` (Gymnasium's reset noise)."""
        raise NotImplementedError

    def _reset_metrics(self, data: mjx.Data) -> dict[str, jax.Array]:
        """The metrics of the reset state (the same names ``step`` reports)."""
        raise NotImplementedError

    def _get_obs(self, data: mjx.Data) -> jax.Array:
        """The observation at ``data``."""
        raise NotImplementedError

    def _uniform_noise(self, key: jax.Array, scale: float) -> tuple[jax.Array, jax.Array]:
        """``init_qpos`` and ``init_qvel`` plus independent uniform noise on ``[-scale, scale]``."""
        key_qpos, key_qvel = jax.random.split(key)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self.init_qpos + jax.random.uniform(key_qpos, (nq,), jnp.float32, -scale, scale)
        qvel = self.init_qvel + jax.random.uniform(key_qvel, (nv,), jnp.float32, -scale, scale)
        return qpos, qvel

    def _body_id(self, name: str) -> int:
        """Index of the body called ``name``."""
        body_id = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body_id < 0:
            raise ValueError(f"no body named {name!r}")
        return int(body_id)

    def _init_physics(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """Fresh data at ``(qpos, qvel)``, with derived quantities (``mj_forward``) where
        :attr:`reset_forward` asks for them.

        MJX's kinematics writes normalized quaternions back into ``qpos``;
        ``mj_forward`` does not, so the given ``qpos`` is put back afterwards
        (Gymnasium's reset observation shows the noisy, unnormalized one).
        """
        qpos = jnp.asarray(qpos, jnp.float32)
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=qpos, qvel=jnp.asarray(qvel, jnp.float32))
        if not self.reset_forward:
            return data
        data = mjx.forward(self.mjx_model, data)
        return data.replace(qpos=qpos)

    def _step_physics(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """Sets ``ctrl = action`` and runs ``frame_skip`` physics steps."""
        data = data.replace(ctrl=jnp.asarray(action, jnp.float32))
        return jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(self.mjx_model, d), data)

    def _rne_postconstraint(self, data: mjx.Data) -> mjx.Data:
        """Fills ``cacc``, ``cfrc_int`` and ``cfrc_ext`` (``mj_rnePostConstraint``)."""
        return mjx.rne_postconstraint(self.mjx_model, data)
