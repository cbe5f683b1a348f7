"""Videos of a trained policy: ``python -m ppo_jax.evaluate RUN_DIR --video out.mp4``.

>>> from ppo_jax import video
>>> video.render("runs/hc", "hc.mp4").summary()          # h264 mp4 (or .gif), streamed to disk
>>> frames = video.render_frames(run, width=320, height=240, max_steps=200)   # uint8[T, H, W, 3]

The run's deterministic policy plays in Gymnasium's own env, as
``python -m ppo_jax.evaluate`` scores it (same loop, same reset seeds, so the
rendered episodes score exactly as the first episodes of that evaluation), and
MuJoCo's offscreen renderer (:class:`mujoco.Renderer`) draws that env's physics
after the reset and after every step, so the video plays in real time at
Gymnasium's ``render_fps`` (``1 / env.dt``: 20 fps for HalfCheetah, 125 for Hopper).

The camera is Gymnasium's default camera of the task (its ``default_camera_config``:
distance, elevation, ...) made to follow the robot: MuJoCo's tracking camera on
the config's ``trackbodyid`` (body 1, the robot's root, where the config names
none, as HalfCheetah's does), centred on that body's subtree centre of mass.
A ``trackbodyid`` of 0 (the world: Reacher) keeps Gymnasium's fixed camera.

OpenGL backend (:func:`gl_backend`): ``$MUJOCO_GL`` if it is set (``egl``,
``osmesa``, ``glfw``); otherwise GLFW where there is a display (or off Linux),
and on a headless Linux machine EGL (a GPU's, or Mesa's software renderer),
or OSMesa where EGL cannot create a context. The choice is made when a video is
rendered, not when ``mujoco`` is imported, so nothing needs setting beforehand.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import dataclasses
import functools
import importlib
import math
import os
import platform
import subprocess
import sys
import warnings
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import mujoco

    from ppo_jax.evaluate import EvalReport
    from ppo_jax.runner import TrainResult

#: Output formats, by file suffix: h264 mp4 through imageio-ffmpeg, GIF through Pillow.
SUFFIXES = (".mp4", ".gif")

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


@dataclasses.dataclass(frozen=True)
class VideoReport:
    """A written video and the score of the episodes it shows."""

    path: Path
    frames: int
    fps: float
    width: int
    height: int
    score: EvalReport

    def summary(self) -> str:
        score = self.score
        returns = ", ".join(f"{r:.2f}" for r in score.returns)
        lengths = ", ".join(str(int(n)) for n in score.lengths)
        return (
            f"video {self.path}: {len(score.returns)} episode(s) of {score.env_id} (gymnasium), return {returns}, "
            f"length {lengths}; {self.frames} frames, {self.width}x{self.height} at {self.fps:g} fps"
        )


# --------------------------------------------------------------------------- OpenGL backend


@contextlib.contextmanager
def _spawning() -> Iterator[None]:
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
        with _spawning():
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


# --------------------------------------------------------------------------- camera


def follow_camera(model: mujoco.MjModel, data: mujoco.MjData, config: Mapping[str, Any]) -> mujoco.MjvCamera:
    """Gymnasium's default camera (``config``, the env's ``default_camera_config``), following the robot.

    Starts as Gymnasium's free camera (looking at the median of the geoms at
    ``data``, from the model's extent away) with ``config`` applied, then tracks
    body ``config["trackbodyid"]`` (1 where absent); body 0, the world, keeps it fixed.
    """
    import mujoco

    camera = mujoco.MjvCamera()
    camera.lookat[:] = np.median(data.geom_xpos, axis=0)
    camera.distance = model.stat.extent
    for key, value in config.items():
        if np.ndim(value) > 0:
            getattr(camera, key)[:] = value
        else:
            setattr(camera, key, value)
    body = int(config.get("trackbodyid", 1))
    if 0 < body < model.nbody:
        camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        camera.trackbodyid = body
    else:
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    return camera


# --------------------------------------------------------------------------- playing and encoding


def _check(episodes: int, width: int, height: int, max_steps: int | None) -> None:
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    if width < 1 or height < 1:
        raise ValueError(f"the frame size {width}x{height} must be positive, e.g. 640x480")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps={max_steps} must be >= 1 or None (whole episodes)")


def check_task(task: str) -> None:
    """Raises ``ValueError`` unless task ``task`` has a MuJoCo env in Gymnasium to render."""
    import envs

    if task not in envs.GYMNASIUM_IDS:
        what = "has no Gymnasium counterpart to play in" if envs.is_mujoco(task) else "is pure JAX: no MuJoCo model"
        raise ValueError(
            f"task {task!r} {what}, so it cannot be rendered; videos work for {', '.join(sorted(envs.GYMNASIUM_IDS))}"
        )


def _load(run: str | Path | TrainResult) -> TrainResult:
    """The run (loaded from its directory), after checking that its task can be rendered."""
    from ppo_jax.config import TrainConfig
    from ppo_jax.runner import load

    if not isinstance(run, (str, Path)):
        check_task(run.config.env)
        return run
    if not (Path(run) / "config.json").exists():
        raise FileNotFoundError(f"{run} is not a run directory (config.json is missing)")
    check_task(TrainConfig.load(Path(run) / "config.json").env)
    return load(run)


@dataclasses.dataclass(frozen=True)
class _Scene:
    """Gymnasium's env of a run, and a renderer and camera settings of its physics."""

    env: Any
    renderer: mujoco.Renderer
    camera_config: Mapping[str, Any]
    fps: float


@contextlib.contextmanager
def _open_scene(result: TrainResult, width: int, height: int) -> Iterator[_Scene]:
    from ppo_jax.evaluate import make_gymnasium_env

    env = make_gymnasium_env(result.config)
    try:
        sim = env.unwrapped
        renderer = open_renderer(sim.model, width, height)
        try:
            config = getattr(getattr(sim, "mujoco_renderer", None), "default_cam_config", None) or {}
            yield _Scene(env, renderer, config, float(sim.metadata.get("render_fps") or 1.0 / sim.dt))
        finally:
            renderer.close()
    finally:
        env.close()


def _play(
    result: TrainResult,
    scene: _Scene,
    sink: Callable[[np.ndarray], Any],
    episodes: int,
    seed: int,
    max_steps: int | None,
) -> EvalReport:
    """Plays the episodes, passing each ``uint8[H, W, 3]`` frame to ``sink``; returns their score."""
    import envs
    from ppo_jax.evaluate import EvalReport, play_gymnasium

    sim = scene.env.unwrapped
    camera = follow_camera(sim.model, sim.data, scene.camera_config)

    def observe(episode: int, step: int) -> None:
        nonlocal camera
        if step == 0:  # a fresh camera each episode, not one gliding back from where the last ended
            camera = follow_camera(sim.model, sim.data, scene.camera_config)
        scene.renderer.update_scene(sim.data, camera)
        sink(scene.renderer.render())

    returns, lengths = play_gymnasium(result.policy, scene.env, episodes, seed, observe=observe, max_steps=max_steps)
    return EvalReport(envs.gymnasium_id(result.config.env), "gymnasium", returns, lengths)


def _check_path(path: Path, width: int, height: int) -> None:
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"cannot write a video to {path}: use a {' or '.join(SUFFIXES)} file name")
    if path.suffix.lower() == ".mp4" and (width % 2 or height % 2):
        raise ValueError(f"an h264 mp4 needs an even width and height, not {width}x{height}")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write {path}: directory {path.parent} does not exist")
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401  (imageio's ffmpeg plugin runs its ffmpeg binary)
        except ImportError as err:
            raise VideoError("writing an mp4 needs imageio-ffmpeg: pip install imageio-ffmpeg") from err


#: The highest GIF frame rate: viewers play frames shorter than 20 ms (some, 60 ms) at 10 fps.
GIF_MAX_FPS = 50.0


def _open_writer(path: Path, fps: float) -> Any:
    """An imageio writer: h264 mp4 through imageio-ffmpeg, or GIF through Pillow."""
    import imageio.v2 as imageio

    if path.suffix.lower() == ".gif":
        return imageio.get_writer(path, mode="I", duration=1000.0 / fps, loop=0)  # ms per frame, in 10 ms steps
    return imageio.get_writer(
        path,
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        pixelformat="yuv420p",
        macro_block_size=2,  # yuv420p needs even sizes; imageio would otherwise resize to multiples of 16
        ffmpeg_log_level="error",
    )


def render(
    run: str | Path | TrainResult,
    path: str | Path,
    episodes: int = 1,
    width: int = 640,
    height: int = 480,
    seed: int = 0,
    max_steps: int | None = None,
) -> VideoReport:
    """Renders the run's deterministic policy, played in Gymnasium, to a video file.

    Args:
      run: a run directory, or a :class:`~ppo_jax.runner.TrainResult`.
      path: an ``.mp4`` (h264, through imageio-ffmpeg) or ``.gif`` (Pillow) file.
      episodes: episodes to play one after the other, with reset seeds ``seed, seed+1, ...``.
      width, height: the frame size in pixels (even, for an mp4).
      seed: the reset seed of the first episode.
      max_steps: end each episode after this many steps (``None``: at
        termination or the run's time limit).

    One frame after each reset and one after each step, at Gymnasium's
    ``render_fps``, written as they are rendered (a GIF keeps every k-th frame,
    at ``render_fps / k`` <= :data:`GIF_MAX_FPS`, so it too plays in real time). Returns the video's
    :class:`VideoReport`, whose ``score`` holds the rendered episodes' returns
    and lengths. Raises ``ValueError`` for a task without a MuJoCo model in
    Gymnasium (``pointmass``), a bad size or file name, ``FileNotFoundError`` for
    a missing run or output directory, and :class:`VideoError` where no OpenGL
    backend works or imageio-ffmpeg is missing.
    """
    path = Path(path)
    _check(episodes, width, height, max_steps)
    _check_path(path, width, height)
    result = _load(run)
    with _open_scene(result, width, height) as scene:
        stride = math.ceil(scene.fps / GIF_MAX_FPS - 1e-9) if path.suffix.lower() == ".gif" else 1
        writer = _open_writer(path, scene.fps / stride)
        rendered = 0

        def write(frame: np.ndarray) -> None:
            nonlocal rendered
            if rendered % stride == 0:
                writer.append_data(frame)
            rendered += 1

        with _spawning():  # imageio starts ffmpeg at the first frame
            try:
                score = _play(result, scene, write, episodes, seed, max_steps)
            finally:
                writer.close()
    return VideoReport(path, math.ceil(rendered / stride), scene.fps / stride, width, height, score)


def render_frames(
    run: str | Path | TrainResult,
    episodes: int = 1,
    width: int = 640,
    height: int = 480,
    seed: int = 0,
    max_steps: int | None = None,
) -> np.ndarray:
    """The frames :func:`render` would write, as ``uint8[T, H, W, 3]`` in memory.

    ``T`` is the episodes' total length plus one frame per reset. Memory:
    ``T * H * W * 3`` bytes, 0.9 GB for a 1000-step episode at 640x480; choose a
    small size or ``max_steps`` for notebooks. Raises as :func:`render` does.
    """
    _check(episodes, width, height, max_steps)
    result = _load(run)
    frames: list[np.ndarray] = []
    with _open_scene(result, width, height) as scene:
        _play(result, scene, frames.append, episodes, seed, max_steps)
    return np.stack(frames)


__all__ = [
    "GIF_MAX_FPS",
    "SUFFIXES",
    "VideoError",
    "VideoReport",
    "check_task",
    "follow_camera",
    "gl_backend",
    "open_renderer",
    "render",
    "render_frames",
]
