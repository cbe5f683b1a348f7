"""Videos of a policy: headless rendering of Gymnasium's physics, mp4/GIF files, the CLI, and refusals."""

from __future__ import annotations

import subprocess
import sys
import warnings

import imageio.v2 as imageio
import numpy as np
import pytest
from conftest import TINY_CONFIG, needs_gl

import ppo_jax
from ppo_jax import TrainConfig, video
from ppo_jax.tools import gl


@pytest.fixture(scope="module")
def cheetah_run(native_tiny_run):
    """A barely trained halfcheetah run on the native backend (the session's, test_native's
    shapes): 20-step episodes in Gymnasium (its time limit); the video plays in Gymnasium
    whatever the run trained on."""
    return native_tiny_run("halfcheetah")


def read_video(path) -> tuple[np.ndarray, dict]:
    """The frames and metadata of a video file (its ffmpeg reader reports an unknown length: iterate)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        with imageio.get_reader(path) as reader:
            return np.stack([frame for frame in reader.iter_data()]), reader.get_meta_data()


@pytest.mark.slow
@needs_gl
def test_frames_show_the_robot_moving(cheetah_run):
    frames = video.render_frames(cheetah_run, width=160, height=120, max_steps=12)
    assert frames.shape == (13, 120, 160, 3) and frames.dtype == np.uint8  # the reset's frame, then one per step
    assert frames.reshape(13, -1).std(axis=1).min() > 20  # the scene, not a blank or constant image
    assert len(np.unique(frames[0].reshape(-1, 3), axis=0)) > 50
    change = np.abs(np.diff(frames.astype(np.int16), axis=0)).mean(axis=(1, 2, 3))
    assert np.all(change > 0), change  # every step changes the picture
    assert change.max() > 2, change  # the robot moves (it falls onto its legs after the reset)


@pytest.mark.slow
@needs_gl
def test_render_writes_an_mp4_of_the_scored_episodes(cheetah_run, tmp_path, monkeypatch):
    report = video.render(cheetah_run, tmp_path / "hc.mp4", episodes=2, width=160, height=120, seed=3, max_steps=10)
    frames, meta = read_video(tmp_path / "hc.mp4")
    assert frames.shape == (22, 120, 160, 3) and report.frames == 22  # 2 episodes x (reset + 10 steps)
    assert meta["fps"] == report.fps == 20  # HalfCheetah-v5: dt 0.05 s, real time
    assert frames.std() > 20
    assert report.score.lengths.tolist() == [10, 10] and "2 episode(s) of HalfCheetah-v5" in report.summary()

    # Whole episodes (the run's 20-step limit) score as the Gymnasium evaluation's first episodes.
    monkeypatch.setattr("ppo_jax.tools.video.GIF_MAX_FPS", 10.0)  # a GIF of a 20 fps task keeps every other frame
    report = video.render(cheetah_run, tmp_path / "hc.gif", width=80, height=60, seed=3)
    np.testing.assert_array_equal(report.score.returns, ppo_jax.evaluate(cheetah_run, episodes=1, seed=3).returns)
    frames, meta = read_video(tmp_path / "hc.gif")
    assert frames.shape[:3] == (11, 60, 80) and report.frames == 11 and report.fps == 10
    assert meta["duration"] == 100  # ms per frame: still real time


@pytest.mark.slow
@needs_gl
def test_frames_larger_than_the_models_offscreen_buffer(cheetah_run):
    frames = video.render_frames(cheetah_run, width=720, height=520, max_steps=1)  # HalfCheetah's buffer: 640x480
    assert frames.shape == (2, 520, 720, 3) and frames.std() > 20


def test_render_refuses_bad_output_before_loading_the_run(tmp_path):
    run = tmp_path / "not-loaded"  # the output is checked first: no run needed
    with pytest.raises(ValueError, match=r"use a \.mp4 or \.gif file name"):
        video.render(run, tmp_path / "hc.avi")
    with pytest.raises(ValueError, match="even width and height"):
        video.render(run, tmp_path / "hc.mp4", width=161, height=120)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        video.render(run, tmp_path / "missing" / "hc.mp4")
    with pytest.raises(ValueError, match="episodes=0 must be >= 1"):
        video.render_frames(run, episodes=0)
    assert not list(tmp_path.iterdir())


def test_gl_backend_choice(monkeypatch):
    libraries = {"EGL", "OSMesa"}  # the OpenGL libraries "installed"
    monkeypatch.setattr(gl, "_find_library", lambda name: name in libraries)
    monkeypatch.setattr(gl, "_egl_works", lambda: True)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert video.gl_backend() == "osmesa"  # the user's choice
    for value, message in [("off", "turns rendering off"), ("vulkan", "not an OpenGL backend")]:
        monkeypatch.setenv("MUJOCO_GL", value)
        with pytest.raises(video.VideoError, match=message):
            video.gl_backend()
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(gl.platform, "system", lambda: "Linux")
    monkeypatch.setenv("DISPLAY", ":0")
    assert video.gl_backend() == "glfw"  # mujoco's default where there is a display
    monkeypatch.delenv("DISPLAY")
    assert video.gl_backend() == "egl"
    monkeypatch.setattr(gl, "_egl_works", lambda: False)
    assert video.gl_backend() == "osmesa"  # EGL is installed but cannot create a context
    libraries.discard("OSMesa")
    assert video.gl_backend() == "egl"  # nothing to fall back to: EGL's own error will say what failed
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    with pytest.raises(video.VideoError, match="libOSMesa is not installed.*apt-get install libosmesa6"):
        video.gl_backend()
    monkeypatch.delenv("MUJOCO_GL")
    libraries.clear()
    with pytest.raises(video.VideoError, match="MUJOCO_GL=egl.*libegl1.*libosmesa6"):
        video.gl_backend()


@pytest.mark.slow
@needs_gl
def test_cli_writes_the_video_and_scores_as_usual(cheetah_run, tmp_path, subprocess_env):
    path = tmp_path / "cli.mp4"
    args = ["--episodes", "2", "--video", str(path), "--video-width", "160", "--video-height", "120"]
    out = subprocess.run(
        [sys.executable, "-m", "ppo_jax.evaluate", str(cheetah_run.run_dir), *args],
        capture_output=True,
        text=True,
        env={k: v for k, v in subprocess_env.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")},
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert (
        f"video {path}: 1 episode(s) of HalfCheetah-v5 (gymnasium)" in out.stdout and "21 frames, 160x120" in out.stdout
    )
    assert "HalfCheetah-v5 (gymnasium), 2 episodes" in out.stdout  # the normal scoring, unchanged
    frames, _ = read_video(path)
    assert frames.shape == (21, 120, 160, 3)


def test_cli_refuses_a_task_without_a_mujoco_model(tmp_path, subprocess_env):
    run_dir = tmp_path / "pm"
    run_dir.mkdir()
    # a config of the pure-JAX task in tiny sizes, refused before loading
    (run_dir / "config.json").write_text(TrainConfig(env="pointmass", **TINY_CONFIG).to_json())
    out = subprocess.run(
        [sys.executable, "-m", "ppo_jax.evaluate", str(run_dir), "--video", str(tmp_path / "pm.mp4")],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=120,
    )
    assert out.returncode == 2, out.stderr
    assert "error: task 'pointmass' is pure JAX: no MuJoCo model" in out.stderr and "halfcheetah" in out.stderr
    assert "Traceback" not in out.stderr and not (tmp_path / "pm.mp4").exists()
