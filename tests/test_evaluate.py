"""Scoring runs: in native Gymnasium and in MJX, from the API and the command line."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import TINY_CONFIG

import ppo_jax
from ppo_jax import TrainConfig


@pytest.fixture(scope="module")
def pointmass_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    # one chunk of the preset: the scoring, not the policy, is under test
    cfg = ppo_jax.preset("pointmass", output_dir=str(out), run_name="pm", progress=False, num_eval_envs=256)
    cfg = cfg.replace(total_timesteps=cfg.steps_per_chunk)
    return ppo_jax.train(cfg)


def test_mjx_backend_agrees_with_the_runs_final_evaluation(pointmass_run):
    report = ppo_jax.evaluate(pointmass_run.run_dir, episodes=256, backend="mjx", seed=1)
    final = pointmass_run.evals
    # Different reset draws: agree within noise (3 standard errors of the two means).
    se = np.hypot(final["return_std"][-1], report.std_return) / np.sqrt(256)
    assert abs(report.mean_return - final["return"][-1]) < 3 * se + 1e-3
    assert report.returns.shape == (256,) and report.backend == "mjx"


def test_gymnasium_backend_refuses_a_task_without_counterpart(pointmass_run):
    with pytest.raises(ValueError, match="no Gymnasium counterpart.*--backend mjx"):
        ppo_jax.evaluate(pointmass_run.run_dir, backend="gymnasium")
    with pytest.raises(ValueError, match="backend='bullet' is unknown"):
        ppo_jax.evaluate(pointmass_run.run_dir, backend="bullet")  # type: ignore[arg-type]


@pytest.mark.slow
def test_gymnasium_backend_scores_a_halfcheetah_run(tmp_path, subprocess_env):
    cfg = TrainConfig(
        env="halfcheetah", episode_length=20, num_eval_envs=2, output_dir=str(tmp_path), run_name="hc", **TINY_CONFIG
    )
    ppo_jax.train(cfg)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "ppo_jax.evaluate",
            str(tmp_path / "hc"),
            "--episodes",
            "3",
            "--seed",
            "4",
            "--json",
            str(tmp_path / "score.json"),
        ],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "HalfCheetah-v5 (gymnasium), 3 episodes" in out.stdout
    import json

    report = json.loads((tmp_path / "score.json").read_text())
    assert report["lengths"] == [20, 20, 20]  # the run's time limit is Gymnasium's max_episode_steps
    # An untrained policy outputs actions near 0: the cheetah barely moves, costs almost nothing.
    assert all(abs(r) < 20 for r in report["returns"])
    assert len(set(report["returns"])) == 3  # different reset seeds


def test_cli_bad_run_directory(tmp_path, subprocess_env):
    out = subprocess.run(
        [sys.executable, "-m", "ppo_jax.evaluate", str(tmp_path / "nothing")],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=120,
    )
    assert out.returncode == 2 and "is not a run directory" in out.stderr and "Traceback" not in out.stderr
