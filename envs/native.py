"""The native backend: MuJoCo's C engine, stepped from inside the compiled program.

``envs.make(name, backend="native")`` runs a task's physics on MuJoCo's batch API (many
simulations of one model on a C++ thread pool, bit-identical to a loop of ``mj_step`` at any
thread count): one call per env step of the whole batch (``vmap_method="broadcast_all"``, so a
``jax.vmap`` over seeds on top is still one call). The call is an XLA FFI call
(:mod:`envs.native_ffi`, the task's hooks then run in XLA in float64) where it builds, else a
``jax.pure_callback`` into ``mujoco.batch`` (the hooks in numpy); both give the same numbers.
``State.physics`` is a :class:`NativeState`, each environment's ``mjSTATE_INTEGRATION`` row and
the task's :attr:`~envs.mujoco.MujocoEnv.fields_before` as the bytes of their float64 numbers,
so a step is a pure function of its inputs and checkpoints hold the exact state. The hooks'
float64 numbers round to float32: Gymnasium's step exactly. A step that fails or reaches
``mjMAXVAL`` is rolled back and truncated: docs/ARCHITECTURE.md#when-a-physics-step-fails.
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading
import types
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import mujoco.batch
import numpy as np
from flax import struct

from envs import native_ffi
from envs.base import MAXVAL, PhysicsView, State, usable_cores

#: Arena of each ``MjData`` of a persistent batch (one ``MjData`` per simulation, which the tasks
#: that read ``cfrc_ext`` need: ``mj_rnePostConstraint`` reads a simulation's whole ``MjData``
#: after the step), in place of the file's larger default; its size changes no number.
ARENA_BYTES = 512 * 1024

_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION

#: The warnings MuJoCo counts when it resets a simulation whose ``qpos``, ``qvel`` or ``qacc``
#: is bad, as indices into ``Batch.warning`` (``int32[nsim, mjNWARNING, 2]``, each simulation's
#: ``MjData.warning``: ``lastinfo`` and ``number``; kept from call to call, zeroed by ``reset``).
_BAD_WARNINGS = np.array(
    [mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC], np.intp
)


@struct.dataclass
class NativeState:
    """One environment's native physics state, exactly (float64 numbers as ``uint32`` pairs, as
    JAX runs without float64).

    Attributes:
      integration: ``uint32[2 * nstate]``, the ``mjSTATE_INTEGRATION`` row.
      before: ``uint32[2 * n]``, the task's :attr:`~envs.mujoco.MujocoEnv.fields_before`
        at this state, flattened (empty for most tasks).
    """

    integration: jax.Array
    before: jax.Array

    def numbers(self) -> tuple[np.ndarray, np.ndarray]:
        """Both parts as float64 numpy arrays (on the host), ``[..., nstate]`` and ``[..., n]``."""
        return _f64(np.asarray(self.integration)), _f64(np.asarray(self.before))


def _any_row(bad: np.ndarray) -> np.ndarray:
    """``bool[n]``: the rows of ``bool[n, k]`` with a true entry. Such rows are rare, and one
    test of the whole array is cheaper than a reduction along its short rows."""
    return bad.any(1) if bad.any() else np.zeros(len(bad), bool)


def _f64(words: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(words).view(np.float64)


def _words(numbers: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(numbers, np.float64).view(np.uint32)


class NativePhysics:
    """The native backend of a :class:`~envs.mujoco.MujocoEnv` (see the module docstring).

    Args:
      task: the task; its ``mj_model`` (solver settings included) is simulated.
      threads: threads of each ``mujoco.batch.Batch`` (``None``: :func:`envs.base.usable_cores`).
    """

    def __init__(self, task: Any, threads: int | None = None):
        self.task = task
        self.threads = usable_cores() if threads is None else int(threads)
        self.rne = "cfrc_ext" in task.fields
        model = task.mj_model
        if self.rne:  # persistent batch: one MjData per simulation, with a smaller arena
            spec = mujoco.MjSpec.from_file(task.xml_path)
            spec.memory = ARENA_BYTES
            model = spec.compile()
            for name in ("solver", "iterations", "ls_iterations"):
                setattr(model.opt, name, getattr(task.mj_model.opt, name))
        self.model: mujoco.MjModel = model
        self.nstate = mujoco.mj_stateSize(model, _INTEGRATION)
        size = lambda spec: mujoco.mj_stateSize(model, spec)  # noqa: E731
        self.qpos_at = slice(
            size(mujoco.mjtState.mjSTATE_TIME), size(mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS)
        )
        self.qvel_at = slice(self.qpos_at.stop, self.qpos_at.stop + model.nv)
        data = mujoco.MjData(model)
        self.field_shapes = {f: np.shape(getattr(data, f)) for f in (*task.fields, *task.fields_before)}
        self.nbefore = sum(math.prod(self.field_shapes[f]) for f in task.fields_before)
        self.derived = tuple(f for f in task.fields if f != "cfrc_ext")
        self._pool: dict[int, list[mujoco.batch.Batch]] = {}
        # Each Batch's MjData for mj_rnePostConstraint. Kept here, not in a threading.local:
        # callbacks run on XLA's threads, whose Python thread state (and its thread-locals)
        # is torn down after every call, and an MjData freed there crashes the process.
        self._scratch: dict[int, mujoco.MjData] = {}
        self._lock = threading.Lock()
        self.call, self.call_why, self.model_key = native_ffi.choose(model)  # XLA FFI, or the Python callback

    # ---------------------------------------------------------------- in the program

    def reset(self, qpos: jax.Array, qvel: jax.Array, key: jax.Array) -> State:
        qpos, qvel = jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)
        if self.call == "ffi":
            out = native_ffi.reset(self, qpos, qvel)
        else:
            out = jax.pure_callback(self._host_reset, self._reset_shapes, qpos, qvel, vmap_method="broadcast_all")
        integration, before, obs, metrics = out
        zero, no = jnp.zeros((), jnp.float32), jnp.zeros((), bool)
        return State(NativeState(integration, before), obs, zero, no, metrics, key, truncated=no)

    def step(self, state: State, action: jax.Array) -> State:
        physics, action = state.physics, jnp.asarray(action, jnp.float32)
        args = (physics.integration, physics.before, action)
        if self.call == "ffi":
            out = native_ffi.step(self, *args)
        else:
            out = jax.pure_callback(self._host_step, self._step_shapes, *args, vmap_method="broadcast_all")
        integration, before, obs, reward, terminated, failed, metrics = out
        # A failed step keeps the observation of the state it is rolled back to
        # (docs/ARCHITECTURE.md#when-a-physics-step-fails).
        obs = jnp.where(failed, state.obs, obs)
        return state.replace(
            physics=NativeState(integration, before),
            obs=obs,
            reward=reward,
            terminated=terminated,
            truncated=failed,
            metrics=metrics,
        )

    @functools.cached_property
    def _probe(self) -> tuple[int, tuple[str, ...]]:
        """The observation size and metric names, from one host reset at the model's ``qpos0``."""
        m = self.model
        _, _, obs, metrics = self._host_reset(m.qpos0[None].astype(np.float32), np.zeros((1, m.nv), np.float32))
        return obs.shape[-1], tuple(sorted(metrics))

    @property
    def _reset_shapes(self) -> tuple[Any, ...]:
        obs_size, names = self._probe
        sds = jax.ShapeDtypeStruct
        return (
            sds((2 * self.nstate,), jnp.uint32),
            sds((2 * self.nbefore,), jnp.uint32),
            sds((obs_size,), jnp.float32),
            {k: sds((), jnp.float32) for k in names},
        )

    @property
    def _step_shapes(self) -> tuple[Any, ...]:
        integration, before, obs, metrics = self._reset_shapes
        sds = jax.ShapeDtypeStruct
        flag = sds((), jnp.bool_)
        return integration, before, obs, sds((), jnp.float32), flag, flag, metrics

    # ---------------------------------------------------------------- on the host

    @contextlib.contextmanager
    def batch(self, nsim: int) -> Iterator[mujoco.batch.Batch]:
        """A ``Batch`` of ``nsim`` simulations for the caller's use alone (made on first
        need, kept for reuse; concurrent callers, e.g. several devices, get their own)."""
        with self._lock:
            free = self._pool.setdefault(nsim, [])
            b = free.pop() if free else None
        if b is None:
            b = mujoco.batch.Batch(self.model, nsim=nsim, nthread=self.threads, persistent=self.rne)
            for f in self.derived:  # bound before the first call, so that every call refreshes them
                b.bind(f)
            if self.rne:
                with self._lock:
                    self._scratch[id(b)] = mujoco.MjData(self.model)
        try:
            yield b
        finally:
            with self._lock:
                self._pool[nsim].append(b)

    def frame(self, rows: Any, derived: dict[str, Any]) -> PhysicsView:
        """The task's view of ``rows`` (``[..., nstate]``) and the derived fields."""
        return PhysicsView(
            qpos=rows[..., self.qpos_at], qvel=rows[..., self.qvel_at], ctrl=rows[..., self.ctrl_at], **derived
        )

    def pack_before(self, d: PhysicsView, lead: tuple[int, ...], xp: Any = np) -> Any:
        """The task's ``fields_before`` of ``d`` as one row per simulation, ``[*lead, nbefore]``."""
        parts = [xp.reshape(getattr(d, f), (*lead, -1)) for f in self.task.fields_before]
        return xp.concatenate(parts, axis=-1) if parts else xp.zeros((*lead, 0))

    def unpack_before(self, numbers: Any) -> dict[str, Any]:
        out, i = {}, 0
        for f in self.task.fields_before:
            size = math.prod(self.field_shapes[f])
            out[f] = numbers[..., i : i + size].reshape(numbers.shape[:-1] + self.field_shapes[f])
            i += size
        return out

    def _cfrc_ext(self, b: mujoco.batch.Batch) -> np.ndarray:
        """``mj_rnePostConstraint``'s ``cfrc_ext`` of every simulation after its last call."""
        data = self._scratch[id(b)]
        out = np.empty((b.nsim,) + self.field_shapes["cfrc_ext"])
        for i in range(b.nsim):
            b.get_data(i, data)
            mujoco.mj_rnePostConstraint(self.model, data)
            out[i] = data.cfrc_ext
        return out

    def _host_reset(self, qpos: np.ndarray, qvel: np.ndarray) -> tuple[Any, ...]:
        """Gymnasium's reset at ``(qpos, qvel)``: ``mj_resetData``, set them, ``mj_forward``."""
        qpos, qvel = np.asarray(qpos), np.asarray(qvel)  # callbacks receive jax.Arrays: no JAX work in here
        lead = qpos.shape[:-1]
        n = math.prod(lead)
        with self.batch(n) as b:
            b.reset(stage=mujoco.mjtStage.mjSTAGE_NONE)
            b.qpos[:] = qpos.reshape(n, -1)
            b.qvel[:] = qvel.reshape(n, -1)
            b.forward()
            rows = b.state.copy()
            derived = {f: b.bind(f).copy() for f in self.derived}
        if self.rne:  # mj_resetData zeroes it and mj_forward does not compute it
            derived["cfrc_ext"] = np.zeros((n,) + self.field_shapes["cfrc_ext"])
        d = self.frame(rows, derived)
        obs = self.task.observe(d, np)
        metrics = self.task.reset_metrics(d, np)
        metrics["physics_resets"] = np.zeros(n)
        return (
            _words(rows).reshape(lead + (-1,)),
            _words(self.pack_before(d, (n,))).reshape(lead + (-1,)),
            np.asarray(obs, np.float32).reshape(lead + (-1,)),
            {k: np.broadcast_to(np.asarray(v, np.float32), (n,)).reshape(lead) for k, v in metrics.items()},
        )

    @functools.cached_property
    def ctrl_at(self) -> slice:
        """Where ``ctrl`` sits in an integration row."""
        S = mujoco.mjtState
        start = mujoco.mj_stateSize(
            self.model, S.mjSTATE_TIME | S.mjSTATE_QPOS | S.mjSTATE_QVEL | S.mjSTATE_ACT | S.mjSTATE_WARMSTART
        )
        return slice(start, start + self.model.nu)

    def _host_step(self, integration: np.ndarray, before: np.ndarray, action: np.ndarray) -> tuple[Any, ...]:
        """One env step of every environment: ``ctrl = action``, ``frame_skip`` substeps."""
        integration, before, action = np.asarray(integration), np.asarray(before), np.asarray(action)
        lead = action.shape[:-1]
        n = math.prod(lead)
        rows = _f64(integration.reshape(n, -1))
        before_numbers = _f64(before.reshape(n, -1))
        action = action.reshape(n, -1)
        failed = np.zeros(n, bool)
        with self.batch(n) as b:
            b.state[:] = rows
            b.ctrl[:] = action
            b.warning[:, _BAD_WARNINGS, 1] = 0  # so that the counters are this call's (a pooled batch keeps them)
            try:
                b.step(nstep=self.task.frame_skip)
            except mujoco.batch.SimulationError as err:  # those simulations kept their state
                failed[np.asarray(err.ids)] = True
            failed |= _any_row(b.warning[:, _BAD_WARNINGS, 1] != 0)  # MuJoCo reset the simulation
            new = b.state.copy()
            derived = {f: b.bind(f).copy() for f in self.derived}
            if self.rne:
                derived["cfrc_ext"] = self._cfrc_ext(b)
        prev = self.frame(rows, self.unpack_before(before_numbers))
        d = self.frame(new, derived)
        task = self.task
        reward, terminated, metrics = task.transition(prev, d, action, np)
        with np.errstate(over="ignore"):  # a float32 overflow is caught below
            obs = np.asarray(task.observe(d, np)).astype(np.float32)
            reward = np.broadcast_to(np.asarray(reward, np.float64), (n,)).astype(np.float32)
        terminated = np.broadcast_to(np.asarray(terminated, bool), (n,)).copy()
        metrics = {k: np.broadcast_to(np.asarray(v, np.float64), (n,)).copy() for k, v in metrics.items()}
        new_before = self.pack_before(d, (n,))

        new, new_before, obs, reward, terminated, unstable, metrics = self.contain_failures(
            rows, new, before_numbers, new_before, failed, obs, reward, terminated, metrics, np
        )
        return (
            _words(new).reshape(lead + (-1,)),
            _words(new_before).reshape(lead + (-1,)),
            obs.reshape(lead + (-1,)),
            reward.reshape(lead),
            terminated.reshape(lead),
            unstable.reshape(lead),
            {k: v.astype(np.float32).reshape(lead) for k, v in metrics.items()},
        )

    def contain_failures(
        self,
        rows: Any,
        new: Any,
        before: Any,
        new_before: Any,
        failed: Any,
        obs: Any,
        reward: Any,
        terminated: Any,
        metrics: dict[str, Any],
        xp: Any,
    ) -> tuple[Any, ...]:
        """A step's outputs with its failed environments rolled back and truncated (on the host in
        numpy, ``[n, ...]``, or traced, one environment; docs/ARCHITECTURE.md#when-a-physics-step-fails).

        Failed: MuJoCo reported or reset it (``failed``), its clock did not advance ``frame_skip``
        substeps, or a position, velocity, state number, observation or reward is bad. Returns
        ``(new, new_before, obs, reward, terminated, unstable, metrics)``, the metrics with
        ``physics_resets``; the observation of a failed step is zero here (``step`` gives back the
        one of the state rolled back to)."""
        ts = float(self.model.opt.timestep)
        row = lambda x: xp.any(x, axis=-1)  # noqa: E731
        unstable = failed | (xp.abs(new[..., 0] - rows[..., 0] - self.task.frame_skip * ts) > 0.5 * ts)
        q = slice(self.qpos_at.start, self.qvel_at.stop)
        unstable = unstable | row(~(xp.abs(rows[..., q]) <= MAXVAL)) | row(~(xp.abs(new[..., q]) <= MAXVAL))
        unstable = unstable | row(~xp.isfinite(new)) | row(~xp.isfinite(obs)) | ~xp.isfinite(reward)
        rolled = unstable[..., None]
        metrics = {k: xp.where(unstable, 0.0, v) for k, v in metrics.items()}
        metrics["physics_resets"] = unstable.astype(xp.float64)
        return (
            xp.where(rolled, rows, new),
            xp.where(rolled, before, new_before),
            xp.where(rolled, 0.0, obs),
            xp.where(unstable, 0.0, reward),
            terminated & ~unstable,
            unstable,
            metrics,
        )

    # ---------------------------------------------------------------- interop

    def state_of(self, data: mujoco.MjData) -> NativeState:
        """The :class:`NativeState` (numpy, unbatched) of a Gymnasium env's ``MjData``, e.g.
        ``envs.reference.make_native(name).unwrapped.data``: the next step continues from it exactly."""
        row = np.empty(self.nstate)
        mujoco.mj_getState(self.model, data, row, _INTEGRATION)
        d = types.SimpleNamespace(**{f: getattr(data, f) for f in self.task.fields_before})
        return NativeState(_words(row), _words(self.pack_before(d, (1,))[0]))
