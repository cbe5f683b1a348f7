"""Many faults, not one: a native training run and a 2-run sweep are killed with SIGKILL
at seeded random moments (while starting, compiling, training, checkpointing, logging)
and resumed after each kill. At the end: every resume started from the newest complete
checkpoint on disk, ``metrics.csv`` has one row per iteration with no gap or repeat,
and the final state equals an uninterrupted run's bit for bit."""

from __future__ import annotations

import concurrent.futures
import json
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

import ppo_jax
from ppo_jax.host.checkpoint import committed_steps
from ppo_jax.host.logs import read_metrics
from ppo_jax.host.sweep import read_spec
from ppo_jax.host.sweep import train_sweep as sweep_runs

#: A tiny HalfCheetah on the native backend: a chunk of 2 iterations takes milliseconds and
#: every chunk is checkpointed, so a kill lands anywhere in the loop.
TINY_NATIVE = [
    "--env", "halfcheetah", "--backend", "native", "--num-envs", "8", "--unroll-length", "4",
    "--num-minibatches", "2", "--update-epochs", "1", "--iterations-per-chunk", "2", "--num-eval-envs", "2",
    "--episode-length", "20", "--eval-every", "0", "--checkpoint-every", "2", "--checkpoint-minutes", "0",
    "--no-progress",
]  # fmt: skip
BATCH = 32  # 8 envs x 4 steps
ITERATIONS = 100


def _saved(runs: list[Path]) -> list[list[int]]:
    return [committed_steps(r / "checkpoints") for r in runs]


def _kill_and_resume(
    command: list[str], resume: list[str], started: Path, runs: list[Path], kills: int, seed: int, env
):
    """Starts ``command``; after each of ``kills`` SIGKILLs at random moments runs ``resume``
    (``command`` again while ``started`` does not exist), and lets the last one finish.
    Returns ``(kills landed, resumes from a checkpoint, problems)``."""
    rng = np.random.default_rng(seed)
    landed, resumes, problems = 0, 0, []
    for i in range(kills + 1):
        argv = resume if started.exists() else command
        before = _saved(runs)
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        if i < kills:
            # Even kills at any moment from the start (imports, config.json, compiling, the first
            # chunks); odd ones inside the training loop, once it has saved a new checkpoint.
            in_loop = i % 2 == 1
            deadline = time.monotonic() + (120.0 if in_loop else rng.uniform(0.5, 6.0))
            while time.monotonic() < deadline and proc.poll() is None:
                if in_loop and _saved(runs) != before:
                    deadline, in_loop = time.monotonic() + rng.uniform(0.0, 1.5), False
                time.sleep(0.02)
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                landed += 1
        out, err = proc.communicate(timeout=600)
        if proc.returncode not in (0, -signal.SIGKILL):
            problems.append(f"{' '.join(argv[2:4])} exited {proc.returncode}: {err[-3000:]}")
        found = re.search(r"resumed \S+ at iteration (\d+)", out)
        if found:
            resumes += 1
            newest = min(max(steps, default=0) for steps in before)
            if int(found.group(1)) != newest:
                problems.append(f"a resume started at {found.group(1)}; the newest complete checkpoint was {newest}")
    if proc.returncode != 0:
        problems.append("the last resume did not finish")
    return landed, resumes, problems


@pytest.mark.slow
def test_twenty_kills_of_a_run_and_a_sweep_lose_nothing_and_end_bit_for_bit(tmp_path, subprocess_env):
    total = ["--total-timesteps", str(ITERATIONS * BATCH)]
    train = [sys.executable, "-m", "ppo_jax.train"]
    run = tmp_path / "run"
    sweep = [sys.executable, "-m", "ppo_jax.sweep"]
    home = tmp_path / "sw"
    runs = [home / f"halfcheetah_ppo_s{s}" for s in (0, 1)]
    # The run and the sweep are killed side by side (their processes mostly start up, one core each).
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        first = pool.submit(
            _kill_and_resume,
            [*train, *TINY_NATIVE, *total, "--output-dir", str(tmp_path), "--run-name", "run"],
            [*train, "--resume", str(run), "--restart", "--no-progress"],
            run / "config.json",
            [run],
            kills=12,
            seed=0,
            env=subprocess_env,
        )
        second = pool.submit(
            _kill_and_resume,
            [*sweep, *TINY_NATIVE, *total, "--seeds", "2", "--output-dir", str(tmp_path), "--name", "sw"],
            [*sweep, "--resume", str(home), "--restart", *total],
            home / "sweep.json",
            runs,
            kills=10,
            seed=1,
            env=subprocess_env,
        )
        one, two = first.result(), second.result()
    kills, resumes = one[0] + two[0], one[1] + two[1]
    print(f"faults: {kills} kills landed, {resumes} resumes from a checkpoint, problems: {one[2] + two[2]}")
    assert not one[2] + two[2]
    assert kills >= 20 and resumes >= 10, (kills, resumes)

    # The uninterrupted twins: the run alone, the sweep as one program (a sweep's run equals its
    # run alone only to rounding: vmapped matrix products may add in another order).
    alone = ppo_jax.train(ppo_jax.load(run).config.replace(output_dir=None, resume=None, run_name=None))
    base = ppo_jax.TrainConfig.from_json(json.dumps(read_spec(home)["base"]))
    together = sweep_runs(base.replace(output_dir=None), [0, 1], log=lambda _: None)
    for r, straight in ((run, alone), *zip(runs, together.runs, strict=True)):
        np.testing.assert_array_equal(read_metrics(r)["iteration"], np.arange(ITERATIONS + 1))  # no gap, no repeat
        got = ppo_jax.load(r)
        assert int(got.state.iteration) == int(straight.state.iteration) == ITERATIONS
        for a, b in zip(jax.tree.leaves(got.state), jax.tree.leaves(jax.device_get(straight.state)), strict=True):
            np.testing.assert_array_equal(a, b)
