"""Training over two processes on localhost (jax.distributed, CPU gloo collectives): the
same parameters as one process with two host devices at the same global batch, a resume,
a signal to one process stopping both, a killed process ending the other with a message,
and launch settings that cannot work."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import TINY_ARGS, cli, logged_iterations, wait_for

from ppo_jax import TrainConfig
from ppo_jax.host.checkpoint import Checkpointer
from ppo_jax.host.logs import read_metrics
from ppo_jax.host.result import load

BATCH = 64  # TINY_ARGS: 8 envs x 8 steps, 2 iterations per chunk


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def env_with(subprocess_env: dict[str, str], host_devices: int) -> dict[str, str]:
    """The environment of a process with ``host_devices`` host devices. ``subprocess_env`` is
    this test process's, which imported ppo_jax: its own device settings must not reach the child."""
    return {**subprocess_env, "PPO_JAX_HOST_DEVICES": str(host_devices)}


def launch(args: list[str], env: dict[str, str], processes: int = 2, port: int | None = None) -> list[subprocess.Popen]:
    """``processes`` train commands that meet at a coordinator on localhost, each with one host device."""
    port = free_port() if port is None else port
    return [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ppo_jax.train",
                *args,
                "--coordinator-address",
                f"127.0.0.1:{port}",
                "--num-processes",
                str(processes),
                "--process-id",
                str(i),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env_with(env, 1),
        )
        for i in range(processes)
    ]


def finish(procs: list[subprocess.Popen], timeout: float = 300) -> list[tuple[int, str, str]]:
    out = []
    for p in procs:
        try:
            stdout, stderr = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        out.append((p.returncode, stdout, stderr))
    return out


def assert_same_state(a, b) -> None:
    for (path, x), y in zip(jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))


@pytest.mark.slow
def test_two_processes_train_as_one_process_with_two_devices_and_resume_bit_for_bit(tmp_path, subprocess_env):
    one = [*TINY_ARGS, "--output-dir", str(tmp_path), "--checkpoint-every", "4", "--checkpoint-minutes", "0"]
    # The reference: one process, two host devices, 8 iterations (checkpoints at 4 and 8).
    reference = subprocess.Popen(
        [sys.executable, "-m", "ppo_jax.train", *one, "--run-name", "one", "--num-devices", "2"]
        + ["--total-timesteps", str(8 * BATCH)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env_with(subprocess_env, 2),
    )
    # Two processes of one host device each, to iteration 4, then resumed to 8.
    results = finish(launch([*one, "--run-name", "two", "--total-timesteps", str(4 * BATCH)], subprocess_env))
    for rc, _, stderr in results:
        assert rc == 0, stderr
    (_, out0, _), (_, out1, _) = results
    assert "on 2 devices of 2 processes" in out0 and "evaluation at 0 env steps" in out0
    assert "evaluation" not in out1 and "run directory" not in out1, "process 1 printed what process 0 reports"
    run = tmp_path / "two"
    saved = json.loads((run / "config.json").read_text())
    assert saved["process_id"] is None and saved["num_processes"] is None, "config.json kept a process's launch"
    ck = Checkpointer(run / "checkpoints")
    assert ck.metadata() == {"num_devices": 2, "num_processes": 2}
    ck.close()
    halfway = load(run).state

    results = finish(launch(["--resume", str(run), "--total-timesteps", str(8 * BATCH)], subprocess_env))
    for rc, _, stderr in results:
        assert rc == 0, stderr
    assert "resumed" in results[0][1]
    rc, _, stderr = finish([reference])[0]
    assert rc == 0, stderr

    ref_ck = Checkpointer(tmp_path / "one" / "checkpoints")
    assert_same_state(halfway, ref_ck.restore(halfway, step=4))
    ref_ck.close()
    assert_same_state(load(run).state, load(tmp_path / "one").state)
    two, ref = read_metrics(run), read_metrics(tmp_path / "one")
    np.testing.assert_array_equal(two["iteration"], np.arange(9))  # one row each, from process 0 only
    for k in ref:
        if k.startswith(("train/", "episode/", "rollout/")):
            np.testing.assert_array_equal(two[k], ref[k], err_msg=k)


@pytest.mark.slow
def test_without_launch_flags_a_slurm_step_is_detected(tmp_path, subprocess_env):
    """What ``srun`` sets for a 2-task step on one node: jax.distributed's own detection
    finds the processes, with no launch flag given."""
    args = [*TINY_ARGS, "--output-dir", str(tmp_path), "--run-name", "slurm", "--total-timesteps", str(2 * BATCH)]
    port = free_port()
    procs = []
    for i in range(2):
        slurm = dict(SLURM_JOB_ID="4242", SLURM_STEP_NODELIST="localhost", SLURM_NTASKS="2", SLURM_PROCID=str(i))
        env = {**env_with(subprocess_env, 1), **slurm, "SLURM_LOCALID": str(i), "JAX_COORDINATOR_PORT": str(port)}
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "ppo_jax.train", *args],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
            )
        )
    results = finish(procs)
    for rc, _, stderr in results:
        assert rc == 0, stderr[-2000:]
    assert "on 2 devices of 2 processes" in results[0][1]
    np.testing.assert_array_equal(read_metrics(tmp_path / "slurm")["iteration"], np.arange(3))


@pytest.mark.slow
def test_a_signal_to_one_process_stops_both_at_the_same_saved_iteration(tmp_path, subprocess_env):
    args = [*TINY_ARGS, "--eval-every", "0", "--checkpoint-minutes", "0", "--total-timesteps", str(10**9)]
    procs = launch([*args, "--output-dir", str(tmp_path), "--run-name", "term"], subprocess_env)
    run = tmp_path / "term"
    wait_for(lambda: logged_iterations(run) >= 20, procs[0])
    procs[1].send_signal(signal.SIGTERM)  # process 1 only: process 0 must learn of it and stop too
    results = finish(procs, timeout=120)
    assert [rc for rc, _, _ in results] == [143, 143], [e for _, _, e in results]
    ck = Checkpointer(run / "checkpoints")
    saved = ck.latest_step()
    ck.close()
    assert "interrupted by SIGTERM: saved iteration" in results[0][1]
    assert int(read_metrics(run)["iteration"][-1]) == saved, "the logs and the checkpoint disagree"


@pytest.mark.slow
def test_a_killed_process_ends_the_other_with_a_message_and_the_run_resumes(tmp_path, subprocess_env):
    # A short heartbeat: a kill that lands while orbax writes a checkpoint is noticed in its
    # barrier only when the heartbeat times out (JAX's default 100 s).
    args = [
        *TINY_ARGS,
        "--eval-every",
        "0",
        "--checkpoint-minutes",
        "0",
        "--checkpoint-every",
        "20",
        "--distributed-timeout",
        "15",
    ]
    procs = launch(
        [*args, "--output-dir", str(tmp_path), "--run-name", "lost", "--total-timesteps", str(10**9)], subprocess_env
    )
    run = tmp_path / "lost"
    ckpt = run / "checkpoints"
    wait_for(lambda: ckpt.is_dir() and any(p.name.isdigit() and int(p.name) >= 40 for p in ckpt.iterdir()), procs[0])
    procs[1].kill()  # SIGKILL: nothing of process 1 runs any more
    t0 = time.monotonic()
    rc, _, stderr = finish(procs[:1], timeout=120)[0]
    procs[1].wait()
    assert rc == 1, stderr[-2000:]
    assert time.monotonic() - t0 < 50, "process 0 waited for the lost process past its heartbeat"
    assert "another process of the run has stopped" in stderr and "--resume" in stderr
    ck = Checkpointer(ckpt)
    kept = ck.latest_step()
    ck.close()
    assert f"the last checkpoint (iteration {kept})" in stderr
    results = finish(launch(["--resume", str(run), "--total-timesteps", str((kept + 4) * BATCH)], subprocess_env))
    for rc, _, stderr in results:
        assert rc == 0, stderr[-2000:]
    assert f"resumed {run} at iteration {kept}" in results[0][1]
    assert int(read_metrics(run)["iteration"][-1]) == kept + 4


@pytest.mark.slow
def test_an_unreachable_coordinator_and_a_missing_process_end_with_a_message(tmp_path, subprocess_env):
    args = [*TINY_ARGS, "--output-dir", str(tmp_path), "--distributed-timeout", "3"]
    port = free_port()
    for pid, says in ((1, "process 1 could not join the coordinator at"), (0, "not every process joined it")):
        t0 = time.monotonic()
        out = cli(
            [*args, "--coordinator-address", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(pid)],
            env_with(subprocess_env, 1),
            timeout=120,
        )
        assert out.returncode == 2, out.stderr[-2000:]
        assert says in out.stderr and "--distributed-timeout" in out.stderr
        assert time.monotonic() - t0 < 60
    assert not any(Path(tmp_path).iterdir()), "a process that never joined wrote something"


@pytest.mark.parametrize(
    "settings,pattern",
    [
        (dict(num_processes=2, process_id=2), r"process_id=2 is out of range for num_processes=2; .* from 0 to 1"),
        (dict(process_id=-1), "process_id=-1 is out of range"),
        (dict(num_processes=0), "num_processes=0 must be a positive integer"),
        (dict(coordinator_address="localhost"), "must be HOST:PORT"),
        (dict(num_processes=3, num_devices=1), r"3 processes x 1 device\(s\) = 3 devices must divide num_envs=8"),
        (dict(distributed_timeout=0.0), "distributed_timeout=0.0 must be > 0"),
    ],
)
def test_launch_settings_that_cannot_work_are_refused(settings, pattern):
    with pytest.raises(ValueError, match=pattern):
        TrainConfig(env="pointmass", num_envs=8, unroll_length=8, num_minibatches=2, **settings)


def test_the_command_line_refuses_a_process_id_out_of_range(subprocess_env):
    out = cli(
        [*TINY_ARGS, "--coordinator-address", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
        subprocess_env,
    )
    assert out.returncode == 2 and "process_id=2 is out of range for num_processes=2" in out.stderr


def test_a_sweep_refuses_launch_settings():
    from ppo_jax.host.sweep import train_sweep as sweep

    cfg = TrainConfig(env="pointmass", num_envs=8, unroll_length=8, num_minibatches=2, output_dir=None)
    with pytest.raises(ValueError, match="a sweep runs in one process"):
        sweep(cfg.replace(num_processes=2, process_id=0, coordinator_address="127.0.0.1:1"), seeds=2)


def test_importing_ppo_jax_leaves_the_environment_of_child_processes_alone(subprocess_env):
    # This process imported ppo_jax (two host devices on this machine's cores) and started JAX.
    assert "host_platform_device_count" not in os.environ.get("XLA_FLAGS", "")
    assert os.environ.get("PJRT_NPROC") == subprocess_env.get("PJRT_NPROC")  # as the test was started
    probe = "import os, ppo_jax, jax; print(len(jax.devices()), os.environ.get('PJRT_NPROC'))"
    for asked in ("1", "3"):
        env = {k: v for k, v in subprocess_env.items() if k != "PJRT_NPROC"}
        out = subprocess.run(
            [sys.executable, "-c", probe], env={**env, "PPO_JAX_HOST_DEVICES": asked}, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        assert out.stdout.split() == [asked, "None"], f"PPO_JAX_HOST_DEVICES={asked}: {out.stdout}"
    # A count the child's own XLA_FLAGS give JAX wins over PPO_JAX_HOST_DEVICES.
    env = {**subprocess_env, "XLA_FLAGS": "--xla_force_host_platform_device_count=3", "PPO_JAX_HOST_DEVICES": "1"}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.split()[0] == "3", out.stdout + out.stderr
