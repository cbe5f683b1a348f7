"""The OpenGL backend MuJoCo's offscreen renderer draws videos with, chosen and checked.

:func:`gl_backend`: ``$MUJOCO_GL`` if it is set (``egl``, ``osmesa``, ``glfw``);
otherwise GLFW where there is a display (or off Linux), and on a headless Linux
machine EGL (a GPU's, or Mesa's software renderer), or OSMesa where EGL cannot
create a context. The choice is made when a video is rendered
(:func:`open_renderer`), not when ``mujoco`` is imported, so nothing needs
setting beforehand.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import functools
import importlib
import os
import platform
import subprocess
import sys
import warnings
from collections.abc import Iterator
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import mujoco

_INSTALL_HINT = (
    "for headless rendering set MUJOCO_GL=egl (a GPU's EGL, or Mesa's software one) or MUJOCO_GL=osmesa; "
    "on Debian/Ubuntu install them with `apt-get install libegl1 libgl1-mesa-dri` or `apt-get install libosmesa6`"
)

# MUJOCO_GL value -> the module of mujoco's context class; other values leave mujoco's own choice.
_CONTEXT_MODULES = {"egl": "mujoco.egl", "osmesa": "mujoco.osmesa", "glfw": "mujoco.glfw"}
_DISABLED = ("disable", "disabled", "off", "false", "0")
_VALID = ("egl", "osmesa", "glfw", "glx", "cgl", "wgl", "enable", "enabled", "on", "true", "1")  # mujoco's


class VideoError(RuntimeError):
    """Rendering or encoding is impossible here (no OpenGL backend, no ffmpeg)."""


@contextlib.contextmanager
def spawning() -> Iterator[None]:
    """Silences JAX's warning about ``os.fork``: a child process that ``exec``s at once
    (ffmpeg, the EGL test) runs none of the parent's threads."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        yield


def _find_library(name: str) -> bool:
    return ctypes.util.find_library(name) is not None


@functools.cache
def _egl_works() -> bool:
    """Whether mujoco's EGL backend creates a context, tried in a child process: once PyOpenGL
    has loaded a platform it cannot switch, so a failed try here would rule out OSMesa too."""
    code = "from mujoco.egl import GLContext; GLContext(8, 8).make_current()"
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    env["MUJOCO_GL"] = "egl"
    try:
        with spawning():
            done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=120)
        return done.returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


def _headless_backend() -> str:
    """EGL, or OSMesa where EGL is missing or cannot create a context (the child-process
    test runs only where both libraries are installed)."""
    chosen = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    if chosen in ("egl", "osmesa"):  # PyOpenGL is bound to that platform: mujoco must match
        return chosen
    egl, osmesa = _find_library("EGL"), _find_library("OSMesa")
    if egl and (not osmesa or _egl_works()):
        return "egl"
    if osmesa:
        return "osmesa"
    raise VideoError(
        "no OpenGL backend for headless rendering: MUJOCO_GL is unset, there is no display, and neither "
        f"libEGL nor libOSMesa is installed; {_INSTALL_HINT}"
    )


def _check_configured(backend: str) -> None:
    """Refuses a ``MUJOCO_GL`` that cannot render, before ``import mujoco`` fails on it less clearly."""
    if backend in _DISABLED:
        raise VideoError(f"MUJOCO_GL={backend} turns rendering off; unset it, or {_INSTALL_HINT}")
    if backend not in _VALID:
        raise VideoError(
            f"MUJOCO_GL={backend} is not an OpenGL backend of MuJoCo; use egl or osmesa (headless) or glfw"
        )
    library = {"egl": "EGL", "osmesa": "OSMesa"}.get(backend)
    if library and not _find_library(library):
        package = {"egl": "libegl1 libgl1-mesa-dri", "osmesa": "libosmesa6"}[backend]
        raise VideoError(
            f"MUJOCO_GL={backend} but lib{library} is not installed; on Debian/Ubuntu: apt-get install {package} "
            "(or unset MUJOCO_GL to use whichever headless backend is installed)"
        )


def gl_backend() -> str:
    """The OpenGL backend videos render with (a ``MUJOCO_GL`` value).

    ``$MUJOCO_GL`` if set; else ``glfw`` where there is a display (``$DISPLAY`` or
    ``$WAYLAND_DISPLAY``) or off Linux (mujoco's own default there); else, headless,
    ``egl``, or ``osmesa`` where EGL is missing or cannot create a context. Raises
    :class:`VideoError` saying what to install or set when no headless backend is
    installed, or ``MUJOCO_GL`` names one that is not (or turns rendering off).
    """
    configured = os.environ.get("MUJOCO_GL", "").strip().lower()
    if configured:
        _check_configured(configured)
        return configured
    if platform.system() != "Linux" or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return "glfw"
    return _headless_backend()


@contextlib.contextmanager
def _gl_context_class(backend: str) -> Iterator[None]:
    """Makes :class:`mujoco.Renderer` create its OpenGL context with ``backend``.

    mujoco binds its context class when it is first imported (from ``$MUJOCO_GL``
    then), and the renderer creates its context from that binding; this swaps the
    binding for the renderer's construction only.
    """
    import mujoco

    if backend not in _CONTEXT_MODULES:  # cgl, wgl, ...: mujoco's own choice
        yield
        return
    try:
        context_class = importlib.import_module(_CONTEXT_MODULES[backend]).GLContext
    except (ImportError, OSError, AttributeError) as err:
        raise VideoError(f"cannot load MuJoCo's {backend} OpenGL backend ({err}); {_INSTALL_HINT}") from err
    binding = sys.modules[mujoco.Renderer.__module__].gl_context  # mujoco.rendering.classic.gl_context
    had, saved = hasattr(binding, "GLContext"), getattr(binding, "GLContext", None)
    binding.GLContext = context_class
    try:
        yield
    finally:
        if had:
            binding.GLContext = saved
        else:
            del binding.GLContext


def open_renderer(model: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """A :class:`mujoco.Renderer` of ``width x height`` frames on :func:`gl_backend`'s backend.

    Enlarges the model's offscreen buffer (``model.vis.global_.offwidth/offheight``,
    a visual setting only) where it is smaller than the frames. Raises
    :class:`VideoError` naming the backend and what to install or set when no
    context can be created.
    """
    import mujoco

    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    backend = gl_backend()
    try:
        with _gl_context_class(backend):
            return mujoco.Renderer(model, height=height, width=width)
    except VideoError:
        raise
    except Exception as err:  # each backend fails its own way: ImportError, RuntimeError, GLError, FatalError
        if "framebuffer is not complete" in str(err):  # a context, but not that large a buffer
            raise VideoError(
                f"OpenGL ({backend}) cannot render {width}x{height} frames: {err}; choose a smaller size"
            ) from err
        raise VideoError(
            f"cannot render {width}x{height} frames with OpenGL backend {backend!r} ({_why(backend)}): "
            f"{type(err).__name__}: {err}; {_INSTALL_HINT}"
        ) from err


def _why(backend: str) -> str:
    """Why :func:`gl_backend` chose ``backend``, for error messages."""
    if os.environ.get("MUJOCO_GL", "").strip():
        return "set by MUJOCO_GL"
    if backend == "glfw":
        return "MUJOCO_GL is unset and there is a display, or this is not Linux"
    return "MUJOCO_GL is unset and there is no display"


__all__ = ["VideoError", "gl_backend", "open_renderer", "spawning"]
