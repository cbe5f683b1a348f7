"""Gymnasium's MuJoCo tasks added to the first five (walker2d, ant, swimmer, pusher and the two
pendulums): each one's policy is scored in Gymnasium as our native task plays it, and renders."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import NATIVE_TINY, cli, needs_gl

import envs
import ppo_jax
from envs.base import State
from ppo_jax import video
from ppo_jax.tools.scoring import make_gymnasium_env

TASKS = ["walker2d", "ant", "swimmer", "pusher", "inverted_pendulum", "inverted_double_pendulum"]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_run(native_tiny_run):
    """``tiny_run(name)``: a barely trained native run of the task, 20-step episodes (the session's)."""
    return native_tiny_run


def play_native(task, policy, data, max_steps: int) -> tuple[float, int]:
    """The return and length of ``policy`` on our native task from Gymnasium's state ``data``."""
    step = jax.jit(jax.vmap(task.step))
    physics = jax.tree.map(lambda x: x[None], task.physics.state_of(data))
    obs = np.asarray(task.physics._host_reset(data.qpos[None], data.qvel[None])[2])  # reset obs at this state
    metrics = {k: jnp.zeros(1) for k in task.metric_names}
    state = State(physics, jnp.asarray(obs), jnp.zeros(1), jnp.zeros(1, bool), metrics, jnp.zeros((1, 2), jnp.uint32))
    state = state.replace(truncated=jnp.zeros(1, bool))
    total, steps = 0.0, 0
    while steps < max_steps:
        action = np.asarray(policy(np.asarray(state.obs[0], np.float32)), np.float32)[None]
        state = step(state, action)
        total += float(state.reward[0])
        steps += 1
        if bool(state.terminated[0]):
            break
    return total, steps


@pytest.mark.parametrize("name", TASKS)
def test_gymnasium_scores_the_policy_as_our_task_plays_it(name, tiny_run):
    """``ppo_jax.evaluate`` plays the run's policy in ``gymnasium.make("<Task>-v5")``; our native
    task, started from each of those episodes' reset states, plays it to the same lengths and
    returns (its steps are Gymnasium's bit for bit; the sums round in float32)."""
    run = tiny_run(name)
    score = ppo_jax.evaluate(run, episodes=2, seed=5)
    assert score.env_id == envs.gymnasium_id(name) and score.backend == "gymnasium"
    env = make_gymnasium_env(run.config)
    task = envs.make(name, backend="native")
    starts = []
    for i in range(2):
        env.reset(seed=5 + i)
        starts.append(env.unwrapped.data.qpos.copy())
        ours, length = play_native(task, run.policy, env.unwrapped.data, run.config.episode_length)
        assert length == score.lengths[i]
        np.testing.assert_allclose(ours, score.returns[i], rtol=1e-5, atol=1e-4)
    env.close()
    assert not np.array_equal(*starts), "the two reset seeds start different episodes"


@needs_gl
@pytest.mark.parametrize("name", TASKS)
def test_each_task_renders_the_robot_moving(name, tiny_run):
    frames = video.render_frames(tiny_run(name), width=96, height=72, max_steps=6)
    assert frames.shape[1:] == (72, 96, 3) and 2 <= len(frames) <= 7  # the reset's frame, then one per step
    assert min(len(np.unique(f.reshape(-1, 3), axis=0)) for f in frames) > 20  # the scene, not a blank image
    # The picture changes as the robot moves: pixels of a moving body, not one. Measured, pixels
    # changed by more than 8 levels from the first frame to the last: Pusher 13 (its arm barely
    # moves in 6 steps), the pendulums 34-39, the others 940-3900 of 6912.
    moved = np.abs(frames[-1].astype(np.int16) - frames[0]).max(-1) > 8
    assert moved.sum() >= 10, moved.sum()


def test_the_command_line_trains_a_task_by_its_gymnasium_id(tmp_path, subprocess_env):
    args = ["--env", "InvertedPendulum-v5", "--backend", "native", "--output-dir", str(tmp_path), "--run-name", "ip"]
    for k, v in NATIVE_TINY.items():
        if k not in ("backend", "progress"):
            args += [f"--{k.replace('_', '-')}", str(v)]
    out = cli([*args, "--no-progress"], subprocess_env)
    assert out.returncode == 0, out.stderr
    config = json.loads((tmp_path / "ip" / "config.json").read_text())
    assert config["env"] == "inverted_pendulum"  # the run names the task one way
    assert config["num_envs"] == NATIVE_TINY["num_envs"]  # the flags override the task's preset
    score = ppo_jax.evaluate(tmp_path / "ip", episodes=1)
    assert score.env_id == "InvertedPendulum-v5" and 1 <= score.lengths[0] <= NATIVE_TINY["episode_length"]
