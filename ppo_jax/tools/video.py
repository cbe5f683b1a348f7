"""Videos of a trained policy (``python -m ppo_jax.evaluate RUN_DIR --video out.mp4``): rendering and writing.

>>> from ppo_jax import video
>>> video.render("runs/hc", "hc.mp4").summary()          # h264 mp4 (or .gif), streamed to disk
>>> frames = video.render_frames(run, width=320, height=240, max_steps=200)   # uint8[T, H, W, 3]

The run's deterministic policy plays in Gymnasium's own env, as
``python -m ppo_jax.evaluate`` scores it (:func:`ppo_jax.tools.scoring.play_gymnasium`:
same loop, same reset seeds, so the rendered episodes score exactly as the first
episodes of that evaluation), and
MuJoCo's offscreen renderer (:class:`mujoco.Renderer`) draws that env's physics
after the reset and after every step, so the video plays in real time at
Gymnasium's ``render_fps`` (``1 / env.dt``: 20 fps for HalfCheetah, 125 for Hopper).

The camera is Gymnasium's default camera of the task (its ``default_camera_config``:
distance, elevation, ...) made to follow the robot: MuJoCo's tracking camera on
the config's ``trackbodyid`` (body 1, the robot's root, where the config names
none, as HalfCheetah's does), centred on that body's subtree centre of mass.
A ``trackbodyid`` of 0 (the world: Reacher) keeps Gymnasium's fixed camera.

The OpenGL backend it draws with is :func:`ppo_jax.tools.gl.gl_backend`'s choice.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ppo_jax.tools.gl import VideoError, open_renderer, spawning
from ppo_jax.tools.scoring import Score, make_gymnasium_env, play_gymnasium

if TYPE_CHECKING:
    import mujoco

    from ppo_jax.host.result import TrainResult

#: Output formats, by file suffix: h264 mp4 through imageio-ffmpeg, GIF through Pillow.
SUFFIXES = (".mp4", ".gif")


@dataclasses.dataclass(frozen=True)
class VideoReport:
    """A written video and the score of the episodes it shows."""

    path: Path
    frames: int
    fps: float
    width: int
    height: int
    score: Score

    def summary(self) -> str:
        score = self.score
        returns = ", ".join(f"{r:.2f}" for r in score.returns)
        lengths = ", ".join(str(int(n)) for n in score.lengths)
        return (
            f"video {self.path}: {len(score.returns)} episode(s) of {score.env_id} (gymnasium), return {returns}, "
            f"length {lengths}; {self.frames} frames, {self.width}x{self.height} at {self.fps:g} fps"
        )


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
        if envs.is_path(task):  # a task of one's own never has a Gymnasium twin: said without importing it
            what = "is a task of one's own (given by its file or module), with no Gymnasium counterpart to play in"
        elif envs.is_mujoco(task):
            what = "has no Gymnasium counterpart to play in"
        else:
            what = "is pure JAX: no MuJoCo model"
        raise ValueError(
            f"task {task!r} {what}, so it cannot be rendered; videos work for {', '.join(sorted(envs.GYMNASIUM_IDS))}"
        )


def _load(run: str | Path | TrainResult) -> TrainResult:
    """The run (loaded from its directory), after checking that its task can be rendered."""
    from ppo_jax.config import TrainConfig
    from ppo_jax.host.result import load

    if not isinstance(run, (str, Path)):
        check_task(run.config.env)
        return run
    if not (Path(run) / "config.json").exists():
        raise FileNotFoundError(f"{run} is not a run directory (config.json is missing)")
    check_task(TrainConfig.load(Path(run) / "config.json").env)
    return load(run, metrics=False)


@dataclasses.dataclass(frozen=True)
class _Scene:
    """Gymnasium's env of a run, and a renderer and camera settings of its physics."""

    env: Any
    renderer: mujoco.Renderer
    camera_config: Mapping[str, Any]
    fps: float


@contextlib.contextmanager
def _open_scene(result: TrainResult, width: int, height: int) -> Iterator[_Scene]:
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
) -> Score:
    """Plays the episodes, passing each ``uint8[H, W, 3]`` frame to ``sink``; returns their score."""
    import envs

    sim = scene.env.unwrapped
    camera = follow_camera(sim.model, sim.data, scene.camera_config)

    def observe(episode: int, step: int) -> None:
        nonlocal camera
        if step == 0:  # a fresh camera each episode, not one gliding back from where the last ended
            camera = follow_camera(sim.model, sim.data, scene.camera_config)
        scene.renderer.update_scene(sim.data, camera)
        sink(scene.renderer.render())

    returns, lengths = play_gymnasium(result.policy, scene.env, episodes, seed, observe=observe, max_steps=max_steps)
    return Score(envs.gymnasium_id(result.config.env), "gymnasium", returns, lengths)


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
      run: a run directory, or a :class:`~ppo_jax.host.result.TrainResult`.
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

        with spawning():  # imageio starts ffmpeg at the first frame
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
    "render",
    "render_frames",
]
