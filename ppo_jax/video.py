"""Videos of a trained policy: ``python -m ppo_jax.evaluate RUN_DIR --video out.mp4``.

>>> from ppo_jax import video
>>> video.render("runs/hc", "hc.mp4").summary()          # h264 mp4 (or .gif), streamed to disk
>>> frames = video.render_frames(run, width=320, height=240, max_steps=200)   # uint8[T, H, W, 3]

The API of the rendering, which lives in :mod:`ppo_jax.tools.video` (playing,
camera, writers) and :mod:`ppo_jax.tools.gl` (the OpenGL backend: ``$MUJOCO_GL``,
else GLFW with a display, else EGL or OSMesa, chosen when a video is rendered).
Its command line is ``python -m ppo_jax.evaluate --video``. The names here are those of
the modules above: a setting such as ``GIF_MAX_FPS`` is read from :mod:`ppo_jax.tools.video`.
"""

from __future__ import annotations

from ppo_jax.tools.gl import VideoError, gl_backend, open_renderer
from ppo_jax.tools.video import (
    GIF_MAX_FPS,
    SUFFIXES,
    VideoReport,
    check_task,
    follow_camera,
    render,
    render_frames,
)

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
