"""Crash safety with real processes: SIGTERM saves like Ctrl-C, ``kill -9`` loses at most
one checkpoint interval and the resumed run ends bit for bit where an uninterrupted one
does, a kill during a checkpoint write leaves the previous one loadable, an output
directory that cannot be written is refused before anything compiles, and a checkpoint
records the device and process counts it was saved from."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import TINY_ARGS, cli, logged_iterations, wait_for

import ppo_jax
from ppo_jax import TrainConfig
from ppo_jax.host.checkpoint import Checkpointer
from ppo_jax.host.logs import read_metrics

#: The tiny pointmass run of TINY_ARGS, whose chunks take milliseconds: it is still training when it is
#: stopped; checkpoints by iteration only.
ARGS = [*TINY_ARGS, "--eval-every", "0", "--checkpoint-minutes", "0"]
BATCH = 64  # 8 envs x 8 steps
ENDLESS = ["--total-timesteps", str(10**9)]


def start(args: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "ppo_jax.train", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def latest_checkpoint(run: Path) -> int:
    ckpt = run / "checkpoints"
    steps = [int(p.name) for p in ckpt.iterdir() if p.name.isdigit()] if ckpt.is_dir() else []
    return max(steps, default=-1)


@pytest.mark.slow
def test_sigterm_saves_and_exits_like_ctrl_c(tmp_path, subprocess_env):
    run = tmp_path / "term"
    proc = start([*ARGS, *ENDLESS, "--output-dir", str(tmp_path), "--run-name", "term"], subprocess_env)
    wait_for(lambda: logged_iterations(run) >= 20, proc)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "Traceback" not in stderr
    saved = re.search(r"interrupted by SIGTERM: saved iteration (\d+); continue with --resume (\S+)", stdout)
    assert saved, stdout
    iteration = int(saved.group(1))
    assert Path(saved.group(2)) == run
    assert latest_checkpoint(run) == iteration >= 20
    # Stopped between chunks: the logs end exactly where the checkpoint does.
    np.testing.assert_array_equal(read_metrics(run)["iteration"], np.arange(iteration + 1))


@pytest.mark.slow
def test_sigterm_stops_a_sweep_between_chunks_with_every_run_saved(tmp_path, subprocess_env):
    """A sweep runs the loop a run does: the signal is held until the chunk ends, every run
    is saved at that iteration with the process and device counts, and the logs end there."""
    args = [*ARGS, *ENDLESS, "--seeds", "2", "--output-dir", str(tmp_path), "--name", "sw"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "ppo_jax.sweep", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=subprocess_env,
    )
    runs = [tmp_path / "sw" / f"pointmass_ppo_s{seed}" for seed in (0, 1)]
    wait_for(lambda: logged_iterations(runs[1]) >= 20, proc)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    saved = re.search(r"interrupted by SIGTERM: saved iteration (\d+); continue with --resume (\S+)", stdout)
    assert saved and Path(saved.group(2)) == tmp_path / "sw", stdout
    iteration = int(saved.group(1))
    for run in runs:
        assert latest_checkpoint(run) == iteration >= 20
        np.testing.assert_array_equal(read_metrics(run)["iteration"], np.arange(iteration + 1))
        ckpt = Checkpointer(run / "checkpoints")
        try:
            assert ckpt.metadata() == {"num_devices": 1, "num_processes": 1}
        finally:
            ckpt.close()


@pytest.mark.slow
def test_kill_9_loses_at_most_one_interval_and_the_resumed_run_ends_bit_for_bit(tmp_path, subprocess_env):
    every = 4
    run = tmp_path / "killed"
    proc = start(
        [*ARGS, *ENDLESS, "--checkpoint-every", str(every), "--output-dir", str(tmp_path), "--run-name", "killed"],
        subprocess_env,
    )
    wait_for(lambda: latest_checkpoint(run) >= 3 * every, proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    logged, kept = logged_iterations(run), latest_checkpoint(run)
    assert 0 <= logged - kept <= every, (logged, kept)

    target = kept + 6  # iterations of the finished run
    out = cli(["--resume", str(run), "--total-timesteps", str(target * BATCH)], subprocess_env)
    assert out.returncode == 0, out.stderr
    assert f"resumed {run} at iteration {kept} " in out.stdout
    np.testing.assert_array_equal(read_metrics(run)["iteration"], np.arange(target + 1))
    resumed = ppo_jax.load(run)
    assert int(resumed.state.iteration) == target

    straight = ppo_jax.train(resumed.config.replace(output_dir=None, resume=None, run_name=None))
    for a, b in zip(jax.tree.leaves(resumed.state.params), jax.tree.leaves(straight.state.params), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(resumed.state.obs_stats.mean, straight.state.obs_stats.mean)


WRITER = """
import sys
import numpy as np
from ppo_jax.host.checkpoint import Checkpointer

ck = Checkpointer(sys.argv[1])
ck.save(1, {"x": np.arange(10.0)})
big = {"x": np.random.default_rng(0).normal(size=(96, 1024, 1024))}  # 768 MB: a write of seconds
print("writing", flush=True)
ck.save(2, big)
print("done", flush=True)
"""


@pytest.mark.slow
def test_a_kill_during_a_checkpoint_write_leaves_the_previous_one_loadable(tmp_path, subprocess_env):
    directory = tmp_path / "ckpt"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(directory)], stdout=subprocess.PIPE, text=True, env=subprocess_env
    )
    assert proc.stdout.readline().strip() == "writing"
    # Kill once the second write is under way (orbax writes into a temporary directory first).
    wait_for(lambda: any(p.name.startswith("2") and not p.name.isdigit() for p in directory.iterdir()), proc, 60)
    time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    rest, _ = proc.communicate(timeout=60)
    assert "done" not in rest, "the write finished before the kill; the test proves nothing"

    ck = Checkpointer(directory)
    try:
        assert ck.latest_step() == 1
        assert ck.committed_latest() == 1  # the cut write's temporary directory does not count
        restored = ck.restore({"x": jax.ShapeDtypeStruct((10,), np.float64)})
        np.testing.assert_array_equal(restored["x"], np.arange(10.0))
        ck.save(2, {"x": np.full(10, 2.0)})  # the cut write does not block the next one
        assert ck.committed_latest() == ck.latest_step() == 2
        again = ck.restore({"x": jax.ShapeDtypeStruct((10,), np.float64)})
        np.testing.assert_array_equal(again["x"], np.full(10, 2.0))
    finally:
        ck.close()


def test_an_output_directory_that_cannot_be_written_is_refused_before_compiling(tmp_path, subprocess_env):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    t0 = time.monotonic()
    out = cli([*ARGS, "--output-dir", str(blocker / "runs")], subprocess_env, timeout=120)
    assert out.returncode == 2
    assert re.search(r"error: cannot write the run directory .*a_file/runs.*choose a writable --output-dir", out.stderr)
    assert "Traceback" not in out.stderr and "compiled" not in out.stdout
    assert blocker.read_text() == "not a directory"
    with pytest.raises(ValueError, match="cannot write the run directory"):
        ppo_jax.train(TrainConfig(env="pointmass", output_dir=str(blocker), progress=False))
    assert time.monotonic() - t0 < 60


@pytest.mark.slow
@pytest.mark.skipif(jax.local_device_count() < 2, reason="needs two host devices")
def test_the_checkpoint_records_the_device_count_and_a_resume_on_another_says_what_changes(tmp_path):
    cfg = TrainConfig(
        env="pointmass",
        num_envs=8,
        unroll_length=8,
        num_minibatches=2,
        update_epochs=1,
        iterations_per_chunk=2,
        num_eval_envs=4,
        total_timesteps=2 * BATCH,
        num_devices=2,
        output_dir=str(tmp_path),
        run_name="two",
        progress=False,
    )
    ppo_jax.train(cfg, log=lambda _: None)
    ck = Checkpointer(tmp_path / "two" / "checkpoints")
    try:
        assert ck.metadata() == {"num_devices": 2, "num_processes": 1}
    finally:
        ck.close()
    lines: list[str] = []
    resumed = cfg.replace(resume=str(tmp_path / "two"), num_devices=1, total_timesteps=4 * BATCH)
    ppo_jax.train(resumed, log=lines.append)
    note = [ln for ln in lines if ln.startswith("note:")]
    assert len(note) == 1 and "saved from 2 device(s)" in note[0] and "--num-devices 2" in note[0], lines
    lines.clear()
    ppo_jax.train(resumed.replace(num_devices=1, total_timesteps=6 * BATCH), log=lines.append)
    assert not [ln for ln in lines if ln.startswith("note:")], "same count: nothing to say"
