"""Base class of the MuJoCo tasks: a task defined once for both physics backends.

A task runs on ``backend="mjx"`` (:mod:`envs.mjx`: MuJoCo's JAX port, float32, traced into
the program, any JAX device) or ``"native"`` (:mod:`envs.native`: MuJoCo's C engine in
float64 through a host callback, Gymnasium's physics exactly). A :class:`MujocoEnv` subclass
writes four hooks: :meth:`~MujocoEnv.reset_qpos_qvel` (reset noise, ``jax.random`` on both
backends), and :meth:`~MujocoEnv.observe`, :meth:`~MujocoEnv.reset_metrics` and
:meth:`~MujocoEnv.transition`, which compute with the array module ``xp`` they are given:
``jax.numpy`` on MJX, one environment at a time under ``jax.vmap``; ``numpy`` on native, in
float64, the whole batch at once (so they index with ``[..., i]`` and reduce over ``axis=-1``).
The built-in tasks write Gymnasium's expressions in Gymnasium's order, so that on native they
round as Gymnasium's do. ``envs.make`` checks a definition (:meth:`MujocoEnv.check_definition`).
The models are Gymnasium's own MJCF files, read from the installed ``gymnasium``; each task
declares MJX's solver settings (:attr:`MujocoEnv.mjx_solver`; docs/ARCHITECTURE.md#solver-settings).
"""

from __future__ import annotations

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
    #: Derived ``MjData`` fields that :meth:`observe`, :meth:`reset_metrics` and :meth:`transition`
    #: read (``qpos``, ``qvel`` and ``ctrl`` are always there). As in ``mj_step``, a step integrates
    #: *after* computing them, so after a step they describe the start of its last substep (with
    #: RK4, its fourth stage), on both engines, as in Gymnasium; ``cfrc_ext`` is computed after
    #: every step (``mj_rnePostConstraint``, as Gymnasium calls it) but not at reset.
    fields: tuple[str, ...] = ()
    #: Derived fields that :meth:`transition` reads from the state *before* a step; the native
    #: backend carries them in its state from one step to the next.
    fields_before: tuple[str, ...] = ()
    #: MJX only: whether a reset computes the derived quantities (``mjx.forward``). A task whose
    #: reset observation and metrics read only ``qpos`` and ``qvel`` sets it ``False``:
    #: ``mjx.step`` begins with a forward pass of its own, so the first step from the
    #: reset state is the same either way (``tests/test_mjx.py`` checks it), while the
    #: reset state's derived fields (``xpos``, ``cinert``, ...) stay as ``mjx.make_data``
    #: leaves them (zeros). Skipping it takes a second copy of MJX's forward pass out of
    #: every program that resets, the training chunk included, which then compiles faster.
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
        per device, ``PJRT_NPROC=1``), the process hangs (docs/BENCHMARKS.md, Large
        batches). ``None`` too where JAX runs on an accelerator (the limit is XLA:CPU's;
        a GPU steps the whole batch in one vmap, as it should).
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
        key, key_physics = jax.random.split(key)
        qpos, qvel = self.reset_qpos_qvel(key_physics)
        return self.physics.reset(qpos, qvel, key)

    def step(self, state: State, action: jax.Array) -> State:
        return self.physics.step(state, action)

    def check_definition(self) -> None:
        """Runs the task's hooks once on the host (numpy, the model at ``qpos0``) and raises
        ``ValueError`` saying what to change where they cannot work on both backends: a hook
        under its former, private name; a field read but not listed in :attr:`fields` /
        :attr:`fields_before` (MJX would give it silently, the native backend cannot); a
        hook that computes with ``jax.numpy`` when given ``numpy``; an observation that is
        not one flat vector per environment, or of another size than a declared
        ``observation_size``; reset noise of the wrong shape; or metrics that differ between
        reset and step. ``envs.make`` calls it on every task it builds."""
        super().check_definition()
        check_definition(self)

    # ---- the task's definition, its hooks (see the module docstring)

    def reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The ``(qpos, qvel)`` an episode starts from, drawn from ``key`` with ``jax.random``
        (Gymnasium's reset noise), float32, on both backends."""
        raise NotImplementedError(_unwritten(self, "reset_qpos_qvel"))

    def observe(self, d: Any, xp: Any) -> Any:
        """The observation at the physics ``d``: one flat vector per environment."""
        raise NotImplementedError(_unwritten(self, "observe"))

    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        """The metrics at the reset state ``d``: the names :meth:`transition` reports."""
        raise NotImplementedError(_unwritten(self, "reset_metrics"))

    def transition(self, before: Any, after: Any, action: Any, xp: Any) -> tuple[Any, Any, dict[str, Any]]:
        """``(reward, terminated, metrics)`` of the step from ``before`` to ``after`` under
        ``action``; ``metrics`` are per-step numbers named as Gymnasium's ``info`` entries."""
        raise NotImplementedError(_unwritten(self, "transition"))

    # ---- helpers for the definitions

    def uniform_noise(self, key: jax.Array, scale: float, qvel_normal: bool = False) -> tuple[jax.Array, jax.Array]:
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

    def body_id(self, name: str) -> int:
        """Index of the body called ``name``."""
        index = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if index < 0:
            raise ValueError(f"no body named {name!r}")
        return int(index)

    @staticmethod
    def no_termination(d: Any, xp: Any) -> Any:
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


#: The hooks' former, private names, and the signatures they have now.
RENAMED_HOOKS: dict[str, str] = {
    "_reset_qpos_qvel": "reset_qpos_qvel(self, key)",
    "_get_obs": "observe(self, d, xp)",
    "_reset_metrics": "reset_metrics(self, d, xp)",
    "_transition": "transition(self, before, after, action, xp)",
}


def check_hook_names(cls: type) -> None:
    """Raises ``ValueError`` naming each hook that ``cls`` (or a class it derives from)
    defines under its former name, and its name now: the backends call the new names only,
    so a hook left under the old one would be ignored, or missing."""
    found = []
    for old, new in RENAMED_HOOKS.items():
        owner = next((k for k in cls.__mro__ if old in vars(k)), None)
        if owner is not None:
            found.append(f"{owner.__name__} defines {old}: the hook is now {new}; rename it")
    if found:
        raise ValueError("\n".join(found))


def _unwritten(task: MujocoEnv, hook: str) -> str:
    """What a base hook that was called says: the task must write it."""
    return f"{type(task).__name__} does not define the hook {hook} (see envs.mujoco and docs/TASKS.md)"


def check_definition(task: MujocoEnv) -> None:
    """:meth:`MujocoEnv.check_definition` of ``task`` (raises ``ValueError``)."""
    check_hook_names(type(task))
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
        outputs = {
            "observe": task.observe(d, np),
            "reset_metrics": task.reset_metrics(d, np),
            "transition": task.transition(before, d, action, np),
        }
    except AttributeError as err:
        raise ValueError(f"{who}: {err}") from None
    for hook, out in outputs.items():
        if any(isinstance(x, jax.Array) for x in jax.tree.leaves(out)):
            raise ValueError(
                f"{who}.{hook} computes with jax.numpy when given xp=numpy: write it with the xp it is given "
                "(xp.concatenate, not jnp.concatenate), so that the native backend computes it in numpy, in float64"
            )
    obs, reset_metrics = np.asarray(outputs["observe"]), outputs["reset_metrics"]
    reward, terminated, metrics = outputs["transition"]
    if obs.ndim != 2 or obs.shape[0] != 1:
        raise ValueError(
            f"{who}.observe must return one flat vector per environment (shape [..., k]: concatenate the parts "
            f"along axis=-1); for one environment it returned shape {obs.shape[1:]}"
        )
    declared = getattr(type(task), "observation_size", None)
    if isinstance(declared, int) and declared != obs.shape[-1]:
        raise ValueError(
            f"{who} declares observation_size = {declared}, but observe returns {obs.shape[-1]} numbers; "
            "fix one of them (or drop the declaration: the size is read from observe)"
        )
    for label, value in (("reward", reward), ("terminated", terminated)):
        if np.size(value) != 1:
            raise ValueError(
                f"{who}.transition's {label} must be one number per environment, got shape {np.shape(value)[1:]}"
            )
    if sorted(reset_metrics) != sorted(metrics):
        raise ValueError(
            f"{who}: reset_metrics reports {sorted(reset_metrics)} but transition {sorted(metrics)}; report the same names"
        )
    qpos, qvel = jax.eval_shape(task.reset_qpos_qvel, jax.ShapeDtypeStruct((2,), jnp.uint32))
    if qpos.shape != (model.nq,) or qvel.shape != (model.nv,):
        raise ValueError(
            f"{who}.reset_qpos_qvel must return qpos[{model.nq}] and qvel[{model.nv}] (the model's nq and nv), "
            f"got {qpos.shape} and {qvel.shape}"
        )
