"""Base class of the MuJoCo tasks: a task defined once for both physics backends.

A task is defined once, against a small physics interface, and runs on either
of two backends (``backend=`` of every MuJoCo task, ``envs.make(name, backend=...)``):

- ``"mjx"`` (:class:`envs.mjx.MjxPhysics`): MuJoCo's JAX port, float32, traced into
  the program like any JAX code; runs wherever JAX does, GPUs included.
- ``"native"`` (:class:`envs.native.NativePhysics`): MuJoCo's C engine
  (``mujoco.batch``, float64) stepped from inside the program through a host
  callback: several times faster on a CPU, and Gymnasium's physics exactly.

The definition is four functions of a subclass, each written once with the
array namespace ``xp`` it is given (``jax.numpy`` on MJX, under ``jax.vmap``,
one environment at a time; ``numpy`` on the native backend, float64, the whole
batch at once: so they index with ``[..., i]`` and reduce over ``axis=-1``):

- ``_reset_qpos_qvel(key)``: Gymnasium's reset noise, drawn with ``jax.random``
  on both backends;
- ``_get_obs(d, xp)``: the observation of the physics data ``d``;
- ``_reset_metrics(d, xp)``: the metrics (Gymnasium's ``info`` entries) at reset;
- ``_transition(before, after, action, xp)``: ``(reward, terminated, metrics)``
  of a step from ``before`` to ``after``, with Gymnasium's expressions in
  Gymnasium's order, so that on the native backend they round as Gymnasium's do.

``d``, ``before`` and ``after`` have the fields of an ``MjData`` (``qpos``,
``qvel``, ``ctrl``, and the derived fields the task lists in :attr:`MujocoEnv.fields`;
``before`` only those in :attr:`MujocoEnv.fields_before`). Like ``mj_step``, a
step integrates *after* computing the derived quantities (``xpos``, ``cinert``,
``cvel``, ``qfrc_actuator``, ...), so after a step those describe the start of the
last substep (with RK4, its fourth stage), on both engines, as in Gymnasium.
Gymnasium calls ``mj_rnePostConstraint`` after every step; tasks that read
``cfrc_ext`` get it computed the same way.

The models are Gymnasium's own MJCF files, read from the installed
``gymnasium`` package, so nothing is copied. The native backend keeps each file's
own solver settings (Newton 100 / 50; PGS 50 for the humanoids) unless told
otherwise; MJX cannot run PGS and is slow at the file's settings, so each task
declares its MJX settings (:attr:`MujocoEnv.mjx_solver`, chosen by measurement:
docs/ARCHITECTURE.md, Solver settings).
"""

from __future__ import annotations

import functools
import os
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import PHYSICS_OPTIONS, check_backend
from envs.base import Env, PhysicsView, State
from envs.mjx import MjxPhysics, mjx

SOLVERS: dict[str, mujoco.mjtSolver] = {
    "newton": mujoco.mjtSolver.mjSOL_NEWTON,
    "cg": mujoco.mjtSolver.mjSOL_CG,
    "pgs": mujoco.mjtSolver.mjSOL_PGS,
}
SOLVER_NAMES = {int(v): k for k, v in SOLVERS.items()}
CONES: dict[str, mujoco.mjtCone] = {
    "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL,
    "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC,
}


def asset_path(xml_file: str) -> str:
    """Path of ``xml_file``: absolute paths as given, else Gymnasium's assets."""
    if os.path.isabs(xml_file):
        return xml_file
    return os.path.join(os.path.dirname(gymnasium.__file__), "envs/mujoco/assets", xml_file)


class MujocoEnv(Env):
    """A task simulated from one of Gymnasium's MJCF files, on either backend.

    Args:
      xml_file: file name in Gymnasium's ``envs/mujoco/assets`` (or an absolute path).
      frame_skip: physics steps per environment step.
      backend: ``"mjx"`` or ``"native"`` (see the module docstring).
      solver: constraint solver, ``"newton"``, ``"cg"`` or ``"pgs"`` (native only);
        ``None``: :attr:`mjx_solver` on MJX, the file's own on native.
      iterations: maximum solver iterations (``None``: as for ``solver``).
      ls_iterations: maximum line-search iterations (``None``: as for ``solver``).
      cone: the friction cone, ``"pyramidal"`` or ``"elliptic"`` (``None``: the file's, pyramidal
        in every Gymnasium file). MJX orients a contact's pyramid otherwise than MuJoCo's C engine
        does (its tangent directions), so with frictional contacts of free bodies (the Ant) the two
        engines agree only with elliptic cones, which do not depend on that orientation.
      threads: native only: threads of the ``mujoco.batch`` that steps the
        environments (``None``: every core this process may use).
    """

    #: The keyword options every MuJoCo task takes besides its own and ``backend`` (see ``envs.check_options``).
    physics_options: tuple[str, ...] = PHYSICS_OPTIONS
    #: MJX's (solver, iterations, line-search iterations) for this task.
    mjx_solver: tuple[str, int, int] = ("newton", 4, 8)
    #: Derived ``MjData`` fields that ``_get_obs`` and ``_transition`` read after a step
    #: (``qpos``, ``qvel`` and ``ctrl`` are always there).
    fields: tuple[str, ...] = ()
    #: Derived fields that ``_transition`` reads from the state *before* a step; the native
    #: backend carries them in its state from one step to the next.
    fields_before: tuple[str, ...] = ()
    #: MJX only: whether a reset computes the derived quantities (``mjx.forward``). A task whose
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
        backend: str = "mjx",
        solver: str | None = None,
        iterations: int | None = None,
        ls_iterations: int | None = None,
        cone: str | None = None,
        threads: int | None = None,
    ) -> None:
        check_backend(backend)
        path = asset_path(xml_file)
        if not os.path.exists(path):
            raise FileNotFoundError(f"MJCF file {path} does not exist")
        mj_model = mujoco.MjModel.from_xml_path(path)
        opt = mj_model.opt
        if backend == "mjx":
            default_solver, default_iterations, default_ls = self.mjx_solver
        else:
            default_solver, default_iterations, default_ls = (
                SOLVER_NAMES[int(opt.solver)],
                opt.iterations,
                opt.ls_iterations,
            )
        solver = default_solver if solver is None else solver
        if solver not in SOLVERS or (backend == "mjx" and solver == "pgs"):
            allowed = ["newton", "cg"] if backend == "mjx" else sorted(SOLVERS)
            hint = " (MJX does not implement PGS; the native backend does)" if solver == "pgs" else ""
            raise ValueError(f"unknown solver {solver!r} for backend {backend!r}: use one of {allowed}{hint}")
        if threads is not None and (backend != "native" or int(threads) < 1):
            raise ValueError(f"threads={threads!r} is an option of the native backend, a positive count of threads")
        if cone is not None:
            if cone not in CONES:
                raise ValueError(f"unknown friction cone {cone!r}: use one of {sorted(CONES)}")
            opt.cone = CONES[cone]
        opt.solver = SOLVERS[solver]
        opt.iterations = int(default_iterations if iterations is None else iterations)
        opt.ls_iterations = int(default_ls if ls_iterations is None else ls_iterations)

        self.xml_path = path
        self.backend = backend
        self.solver = solver
        self.iterations = int(opt.iterations)
        self.ls_iterations = int(opt.ls_iterations)
        self.cone = {int(v): k for k, v in CONES.items()}[int(opt.cone)]
        self.mj_model: mujoco.MjModel = mj_model
        self.frame_skip = int(frame_skip)
        self.dt = float(mj_model.opt.timestep) * self.frame_skip
        self.init_qpos: np.ndarray = mj_model.qpos0.copy()  # float64, as Gymnasium's
        self.init_qvel: np.ndarray = np.zeros(mj_model.nv)
        check_fields(self)
        if backend == "mjx":
            self.physics: Any = MjxPhysics(self)
        else:
            from envs.native import NativePhysics

            self.physics = NativePhysics(self, threads)

    @property
    def mjx_model(self) -> mjx.Model:
        """The MJX model (MJX backend only)."""
        if self.backend != "mjx":
            raise AttributeError(f"a task on the {self.backend!r} backend has no MJX model")
        return self.physics.model

    @property
    def max_vmap(self) -> int | None:
        """Most environments to step in one ``jax.vmap`` (``envs.Batch`` groups larger
        batches with ``lax.map``; XLA:CPU gains nothing from wider vmaps anyway).
        ``None`` on the native backend, which steps any batch in one host call.

        MJX: from about ``4e5 / nv**3`` environments per call, jaxlib's batched LAPACK
        Cholesky (MJX's Newton solver factors an ``nv x nv`` matrix per environment)
        splits the batch over XLA's CPU thread pool and waits for it; when every pool
        thread is running a device's program and waits the same way (one PJRT thread
        per device, ``PJRT_NPROC=1``), the process hangs. Measured on two host devices:
        HalfCheetah (nv 9) ran with 512 per call and hung with 1024; Humanoid (nv 23)
        ran with 32 and hung with 256. ``None`` too where JAX runs on an accelerator (the
        limit is XLA:CPU's; a GPU steps the whole batch in one vmap, as it should).
        """
        if self.backend != "mjx" or jax.default_backend() != "cpu":
            return None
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
        self.checked_definition  # noqa: B018  (once per task, on the host, before the first trace)
        key, key_physics = jax.random.split(key)
        qpos, qvel = self._reset_qpos_qvel(key_physics)
        return self.physics.reset(qpos, qvel, key)

    def step(self, state: State, action: jax.Array) -> State:
        self.checked_definition  # noqa: B018
        return self.physics.step(state, action)

    @functools.cached_property
    def checked_definition(self) -> bool:
        """Runs the task's definition once on the host (numpy, the model at ``qpos0``) and
        raises ``ValueError`` saying what to change where it cannot work on both backends: a
        field it reads but does not list in :attr:`fields` / :attr:`fields_before` (MJX would
        give it silently, the native backend cannot), a name that is not an ``MjData`` array,
        an observation that is not one flat vector per environment, or of another size than
        a declared ``observation_size``, reset noise of the wrong shape, or metrics that differ
        between reset and step. ``True`` once passed (cached: the check runs once)."""
        check_definition(self)
        return True

    # ---- the task's definition (see the module docstring)

    def _reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The task's random initial ``(qpos, qvel)`` (Gymnasium's reset noise), float32."""
        raise NotImplementedError

    def _get_obs(self, d: Any, xp: Any = jnp) -> Any:
        """The observation at ``d``."""
        raise NotImplementedError

    def _reset_metrics(self, d: Any, xp: Any = jnp) -> dict[str, Any]:
        """The metrics of the reset state (the same names ``_transition`` reports)."""
        raise NotImplementedError

    def _transition(self, before: Any, after: Any, action: Any, xp: Any = jnp) -> tuple[Any, Any, dict[str, Any]]:
        """``(reward, terminated, metrics)`` of the step from ``before`` to ``after`` under ``action``."""
        raise NotImplementedError

    # ---- helpers for the definitions

    def _uniform_noise(self, key: jax.Array, scale: float, qvel_normal: bool = False) -> tuple[jax.Array, jax.Array]:
        """``init_qpos`` and ``init_qvel`` plus independent noise: uniform on ``[-scale, scale]``
        on qpos, and on qvel too, or ``scale`` times a standard normal where ``qvel_normal``
        (Gymnasium's HalfCheetah, Ant and InvertedDoublePendulum)."""
        key_qpos, key_qvel = jax.random.split(key)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = self.init_qpos.astype(np.float32) + jax.random.uniform(key_qpos, (nq,), jnp.float32, -scale, scale)
        if qvel_normal:
            qvel = self.init_qvel.astype(np.float32) + scale * jax.random.normal(key_qvel, (nv,), jnp.float32)
        else:
            qvel = self.init_qvel.astype(np.float32) + jax.random.uniform(key_qvel, (nv,), jnp.float32, -scale, scale)
        return qpos, qvel

    def _body_id(self, name: str) -> int:
        """Index of the body called ``name``."""
        body_id = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body_id < 0:
            raise ValueError(f"no body named {name!r}")
        return int(body_id)

    @staticmethod
    def _no_termination(d: Any, xp: Any) -> Any:
        """``terminated`` of a task that never terminates, shaped like ``d``'s batch."""
        return xp.zeros(d.qpos.shape[:-1], bool)

    # ---- MJX only (tests and scripts compare MJX with native MuJoCo from given states)

    def reset_to(
        self,
        qpos: jax.Array,
        qvel: jax.Array,
        qacc_warmstart: jax.Array | None = None,
        key: jax.Array | None = None,
    ) -> State:
        """MJX: the state a reset to ``(qpos, qvel)`` gives: physics (with derived quantities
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
        if self.backend != "mjx":
            raise ValueError("reset_to is for the MJX backend; the native backend starts from envs.native states")
        key = jax.random.PRNGKey(0) if key is None else key
        return self.physics.reset(qpos, qvel, key, qacc_warmstart)


def check_fields(task: MujocoEnv) -> None:
    """Raises ``ValueError`` unless the task's :attr:`~MujocoEnv.fields` and
    :attr:`~MujocoEnv.fields_before` name ``MjData`` arrays (``fields_before`` among ``fields``)."""
    who = type(task).__name__
    data = mujoco.MjData(task.mj_model)
    for attr in ("fields", "fields_before"):
        names = getattr(task, attr)
        if isinstance(names, str) or not all(isinstance(f, str) for f in names):
            raise ValueError(f"{who}.{attr} must be a tuple of field names, e.g. ('xpos',); got {names!r}")
        for f in names:
            if f in ("qpos", "qvel", "ctrl"):
                raise ValueError(f"{who}.{attr} lists {f!r}, which every task sees anyway: drop it")
            if not isinstance(getattr(data, f, None), np.ndarray):
                raise ValueError(f"{who}.{attr} lists {f!r}, which is not an array field of mujoco.MjData")
    missing = sorted(set(task.fields_before) - set(task.fields))
    if missing:
        raise ValueError(
            f"{who}.fields_before lists {missing}, which fields must list too (they are read after a step)"
        )


def check_definition(task: MujocoEnv) -> None:
    """The check of :attr:`MujocoEnv.checked_definition` (raises ``ValueError``)."""
    who = type(task).__name__
    model = task.mj_model
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)

    def view(names: tuple[str, ...]) -> PhysicsView:
        arrays = {"qpos": data.qpos, "qvel": data.qvel, "ctrl": data.ctrl, **{f: getattr(data, f) for f in names}}
        return PhysicsView(**{k: np.array(v)[None] for k, v in arrays.items()})

    d, before = view(task.fields), view(task.fields_before)
    action = np.zeros((1, model.nu), np.float32)
    try:
        obs = np.asarray(task._get_obs(d, np))
        reset_metrics = task._reset_metrics(d, np)
        reward, terminated, metrics = task._transition(before, d, action, np)
    except AttributeError as err:
        raise ValueError(f"{who}: {err}") from None
    if obs.ndim != 2 or obs.shape[0] != 1:
        raise ValueError(
            f"{who}._get_obs must return one flat vector per environment (shape [..., k]: concatenate the parts "
            f"along axis=-1); for one environment it returned shape {obs.shape[1:]}"
        )
    declared = getattr(type(task), "observation_size", None)
    if isinstance(declared, int) and declared != obs.shape[-1]:
        raise ValueError(
            f"{who} declares observation_size = {declared}, but _get_obs returns {obs.shape[-1]} numbers; "
            "fix one of them (or drop the declaration: the size is read from _get_obs)"
        )
    for label, value in (("reward", reward), ("terminated", terminated)):
        if np.size(value) != 1:
            raise ValueError(
                f"{who}._transition's {label} must be one number per environment, got shape {np.shape(value)[1:]}"
            )
    if sorted(reset_metrics) != sorted(metrics):
        raise ValueError(
            f"{who}: _reset_metrics reports {sorted(reset_metrics)} but _transition {sorted(metrics)}; report the same names"
        )
    qpos, qvel = jax.eval_shape(task._reset_qpos_qvel, jax.ShapeDtypeStruct((2,), jnp.uint32))
    if qpos.shape != (model.nq,) or qvel.shape != (model.nv,):
        raise ValueError(
            f"{who}._reset_qpos_qvel must return qpos[{model.nq}] and qvel[{model.nv}] (the model's nq and nv), "
            f"got {qpos.shape} and {qvel.shape}"
        )
