"""The native backend's XLA FFI calls (``native_ffi.cc``): built with the machine's C++ compiler
on first use into the cache, loaded and registered with JAX once per process.

:func:`choose` says which call the native backend makes: these, or, where they cannot be built
(no compiler, a failed build) or ``PPO_JAX_NATIVE_CALL=callback`` asks, ``jax.pure_callback``
into Python, with the reason. Both give the same numbers, bit for bit.
"""

from __future__ import annotations

import ctypes
import fcntl
import functools
import hashlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

SOURCE = Path(__file__).with_name("native_ffi.cc")
#: ``PPO_JAX_NATIVE_CALL``: ``ffi`` (the default, where it builds) or ``callback``.
CALL_VARIABLE = "PPO_JAX_NATIVE_CALL"


class Unavailable(RuntimeError):
    """The FFI calls cannot be used here; the message says why."""


def _cache_dir() -> Path:
    base = os.environ.get("PPO_JAX_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "ppo_jax"
    )
    return Path(base) / "native_ffi"


def _build_inputs() -> tuple[list[str], str]:
    """The compiler command's flags (without output) and a key of everything the build reads."""
    import jax
    import jaxlib
    import mujoco

    mujoco_dir = Path(mujoco.__file__).parent
    libs = sorted(mujoco_dir.glob("libmujoco.so*"))
    if not libs:
        raise Unavailable(f"no libmujoco.so in {mujoco_dir}")
    flags = [
        "-O2",
        "-shared",
        "-fPIC",
        "-std=c++17",
        f"-I{jax.ffi.include_dir()}",
        f"-I{mujoco_dir / 'include'}",
        str(SOURCE),
        f"-L{mujoco_dir}",
        f"-l:{libs[-1].name}",
        f"-Wl,-rpath,{mujoco_dir}",
    ]
    key = hashlib.sha256(
        "\n".join([SOURCE.read_text(), *flags, mujoco.__version__, jaxlib.__version__, sys.version]).encode()
    ).hexdigest()[:16]
    return flags, key


def _build(target: Path, flags: list[str]) -> None:
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++") or shutil.which("clang++")
    if compiler is None:
        raise Unavailable("no C++ compiler found (g++, c++ or clang++; or set CXX)")
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=target.parent, suffix=".so", delete=False) as tmp:
        partial = Path(tmp.name)
    try:
        try:
            done = subprocess.run([compiler, *flags, "-o", str(partial)], capture_output=True, text=True)
        except OSError as err:
            raise Unavailable(f"the C++ compiler {compiler} cannot run ({err})") from None
        if done.returncode != 0:
            raise Unavailable(f"building {SOURCE.name} failed: {done.stderr.strip().splitlines()[-1:]}")
        os.replace(partial, target)  # atomic: a concurrent build writes the same file
    finally:
        partial.unlink(missing_ok=True)


def choose(model: Any) -> tuple[str, str, int]:
    """``(call, why, key)``: how the native backend calls MuJoCo for ``model`` (``"ffi"`` or
    ``"callback"``), why, and the key the FFI handlers know the model by (0 for the callback)."""
    choice = os.environ.get(CALL_VARIABLE, "ffi")
    if choice not in ("ffi", "callback"):
        raise ValueError(f"{CALL_VARIABLE}={choice!r}: use ffi (the default) or callback")
    if choice == "callback":
        return "callback", f"{CALL_VARIABLE}=callback", 0
    try:
        lib = load()
    except Unavailable as err:
        return "callback", f"the XLA FFI call is unavailable: {err}", 0
    return "ffi", "an XLA FFI call, no Python per step", int(lib.ppo_register_model(ctypes.c_void_p(model._address)))


@functools.cache
def load() -> ctypes.CDLL:
    """The built library, its handlers registered with JAX as ``ppo_native_step``,
    ``ppo_native_reset`` and ``ppo_identity``; raises :class:`Unavailable` where it cannot be built."""
    import jax

    flags, key = _build_inputs()
    target = _cache_dir() / f"ppo_jax_native_{key}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        with open(target.parent / ".lock", "w") as lock:  # one process builds, the others wait for it
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not target.exists():
                _build(target, flags)
    lib = ctypes.CDLL(str(target))
    lib.ppo_register_model.restype = ctypes.c_int64
    lib.ppo_register_model.argtypes = [ctypes.c_void_p]
    lib.ppo_physics_ns.restype = ctypes.c_int64
    targets = (
        ("ppo_native_step", lib.PpoNativeStep),
        ("ppo_native_reset", lib.PpoNativeReset),
        ("ppo_identity", lib.PpoIdentity),
    )
    for name, symbol in targets:
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(symbol), platform="cpu")
    return lib


# ---------------------------------------------------------------- in the program


def _f64(words: Any, shape: tuple[int, ...]) -> Any:
    """``uint32[..., 2k]`` words as the float64 numbers they hold, ``[..., *shape]`` (under x64)."""
    import jax
    import jax.numpy as jnp

    pairs = words.reshape(words.shape[:-1] + (-1, 2))
    return jax.lax.bitcast_convert_type(pairs, jnp.float64).reshape(words.shape[:-1] + shape)


def _words(numbers: Any) -> Any:
    """float64 numbers ``[..., k]`` as their ``uint32[..., 2k]`` words (under x64)."""
    import jax
    import jax.numpy as jnp

    pairs = jax.lax.bitcast_convert_type(numbers, jnp.uint32)
    return pairs.reshape(pairs.shape[:-2] + (-1,))


class _NumpyOrder:
    """``jax.numpy`` for a task's hooks, with float32 ``square`` and ``sum`` computed as numpy
    computes them (the hooks' float32 terms, of the action, are then numpy's to the bit): a
    square rounded from float64, so that XLA cannot contract it into a fused multiply-add, and
    numpy's pairwise summation order. Everything else is ``jax.numpy`` itself."""

    def __getattr__(self, name: str) -> Any:
        import jax.numpy as jnp

        return getattr(jnp, name)

    @staticmethod
    def square(x: Any) -> Any:
        import jax.numpy as jnp

        x = jnp.asarray(x)
        if x.dtype != jnp.float32:
            return jnp.square(x)
        wide = x.astype(jnp.float64)
        return _opaque((wide * wide).astype(jnp.float32))

    @staticmethod
    def sum(x: Any, axis: Any = None, **kwargs: Any) -> Any:
        import jax.numpy as jnp

        x = jnp.asarray(x)
        if x.dtype != jnp.float32 or kwargs:
            return jnp.sum(x, axis=axis, **kwargs)
        axes = tuple(range(x.ndim)) if axis is None else (axis,) if isinstance(axis, int) else tuple(axis)
        axes = tuple(sorted(a % x.ndim for a in axes))
        if axes != tuple(range(x.ndim - len(axes), x.ndim)):  # numpy adds the rows of other axes in turn
            return jnp.sum(x, axis=axis)
        flat = x.reshape(x.shape[: x.ndim - len(axes)] + (-1,))
        return _pairwise([flat[..., i] for i in range(flat.shape[-1])])


def _opaque(x: Any) -> Any:
    """``x`` through the library's identity call, which XLA cannot fuse its consumers with."""
    import jax

    call = jax.ffi.ffi_call("ppo_identity", jax.ShapeDtypeStruct(x.shape, x.dtype), vmap_method="broadcast_all")
    return call(x)


def _pairwise(items: list[Any]) -> Any:
    """numpy's pairwise summation of ``items`` in its order (``pairwise_sum``, blocks of 128)."""
    n = len(items)
    if n < 8:
        total = -0.0
        for item in items:
            total = total + item
        return total
    if n <= 128:
        r = items[:8]
        i = 8
        while i < n - n % 8:
            r = [r[j] + items[i + j] for j in range(8)]
            i += 8
        total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        for item in items[i:]:
            total = total + item
        return total
    half = n // 2
    half -= half % 8
    return _pairwise(items[:half]) + _pairwise(items[half:])


NUMPY_ORDER = _NumpyOrder()


def _outputs(physics: Any) -> tuple[list[Any], str]:
    """The derived fields' result shapes (as words) and their names for the handler."""
    import jax
    import jax.numpy as jnp

    shapes = [jax.ShapeDtypeStruct((2 * math.prod(physics.field_shapes[f]),), jnp.uint32) for f in physics.derived]
    return shapes, ",".join(physics.derived)


def _batched_in_x64(fn: Any) -> Any:
    """``fn`` (arrays in and out, float64 only inside) whose ``jax.vmap`` traces ``fn`` anew.

    A vmap applied to a traced program (the runs of a sweep: a vmap over the chunk's
    ``lax.scan``) batches each operation of it by its batching rule, outside ``fn``'s
    ``jax.enable_x64`` and so with float64 truncated to float32. Under
    ``jax.custom_batching.custom_vmap`` the rule is this one instead: ``jax.vmap(fn)``,
    traced inside ``fn``'s own x64 context, and itself batched the same way."""
    import jax

    wrapped = jax.custom_batching.custom_vmap(fn)

    @wrapped.def_vmap
    def rule(axis_size: int, in_batched: Any, *args: Any) -> Any:
        axes = tuple(jax.tree.map(lambda b: 0 if b else None, batched) for batched in in_batched)
        out = _batched_in_x64(jax.vmap(fn, in_axes=axes, axis_size=axis_size))(*args)
        return out, jax.tree.map(lambda _: True, out)

    return wrapped


def reset(physics: Any, qpos: Any, qvel: Any) -> tuple[Any, ...]:
    """:meth:`envs.native.NativePhysics._host_reset` as an FFI call and the task's hooks in XLA."""
    return _batched_in_x64(functools.partial(_reset, physics))(qpos, qvel)


def step(physics: Any, integration: Any, before: Any, action: Any) -> tuple[Any, ...]:
    """:meth:`envs.native.NativePhysics._host_step` as an FFI call and the task's hooks in XLA;
    a failed step is rolled back the same way (docs/ARCHITECTURE.md#when-a-physics-step-fails)."""
    return _batched_in_x64(functools.partial(_step, physics))(integration, before, action)


def _reset(physics: Any, qpos: Any, qvel: Any) -> tuple[Any, ...]:
    import jax
    import jax.numpy as jnp
    import numpy as np

    shapes, fields = _outputs(physics)
    rows_shape = jax.ShapeDtypeStruct((2 * physics.nstate,), jnp.uint32)
    call = jax.ffi.ffi_call("ppo_native_reset", (rows_shape, *shapes), vmap_method="broadcast_all")
    rows_words, *derived_words = call(
        qpos,
        qvel,
        model=np.int64(physics.model_key),
        nthread=np.int32(physics.threads),
        persistent=np.int32(physics.rne),
        fields=fields,
    )
    task = physics.task
    with jax.enable_x64(True):
        rows = _f64(rows_words, (physics.nstate,))
        derived = {f: _f64(w, physics.field_shapes[f]) for f, w in zip(physics.derived, derived_words, strict=True)}
        if physics.rne:  # mj_resetData zeroes it and mj_forward does not compute it
            derived["cfrc_ext"] = jnp.zeros(physics.field_shapes["cfrc_ext"], jnp.float64)
        d = physics.frame(rows, derived)
        obs = jnp.asarray(task.observe(d, NUMPY_ORDER), jnp.float32)
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in task.reset_metrics(d, NUMPY_ORDER).items()}
        metrics["physics_resets"] = jnp.zeros((), jnp.float32)
        before = _words(physics.pack_before(d, (), jnp).astype(jnp.float64))
    return rows_words, before, obs, metrics


def _step(physics: Any, integration: Any, before: Any, action: Any) -> tuple[Any, ...]:
    import jax
    import jax.numpy as jnp
    import numpy as np

    shapes, fields = _outputs(physics)
    if physics.rne:
        shapes.append(jax.ShapeDtypeStruct((2 * math.prod(physics.field_shapes["cfrc_ext"]),), jnp.uint32))
    head = (jax.ShapeDtypeStruct(integration.shape, jnp.uint32), jax.ShapeDtypeStruct((), jnp.bool_))
    call = jax.ffi.ffi_call("ppo_native_step", (*head, *shapes), vmap_method="broadcast_all")
    task = physics.task
    new_words, failed, *derived_words = call(
        integration,
        action,
        model=np.int64(physics.model_key),
        nthread=np.int32(physics.threads),
        persistent=np.int32(physics.rne),
        nstep=np.int32(task.frame_skip),
        fields=fields,
        rne=np.int32(physics.rne),
    )
    names = (*physics.derived, "cfrc_ext") if physics.rne else physics.derived
    with jax.enable_x64(True):
        rows, new = _f64(integration, (physics.nstate,)), _f64(new_words, (physics.nstate,))
        before_numbers = _f64(before, (physics.nbefore,))
        derived = {f: _f64(w, physics.field_shapes[f]) for f, w in zip(names, derived_words, strict=True)}
        prev = physics.frame(rows, physics.unpack_before(before_numbers))
        d = physics.frame(new, derived)
        reward, terminated, metrics = task.transition(prev, d, action, NUMPY_ORDER)
        obs = jnp.asarray(task.observe(d, NUMPY_ORDER)).astype(jnp.float32)
        reward = jnp.asarray(reward, jnp.float64).astype(jnp.float32)
        terminated = jnp.asarray(terminated, bool)
        metrics = {k: jnp.asarray(v, jnp.float64) for k, v in metrics.items()}
        new_before = physics.pack_before(d, (), jnp).astype(jnp.float64)

        new, new_before, obs, reward, terminated, unstable, metrics = physics.contain_failures(
            rows, new, before_numbers, new_before, failed, obs, reward, terminated, metrics, jnp
        )
        metrics = {k: v.astype(jnp.float32) for k, v in metrics.items()}
        return _words(new), _words(new_before), obs, reward, terminated, unstable, metrics
