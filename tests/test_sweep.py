"""Sweeps (``ppo_jax.sweep``): K runs in one compiled program equal K separate runs; per-run
directories, the summary and the plot; what cannot be swept is refused; a diverging run
is marked and the others go on; resume; the run grouping under ``max_vmap``."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_ARGS, leaves_equal, small

import ppo_jax
from envs.wrappers import largest_divisor
from ppo_jax.core import program as programs
from ppo_jax.core.program import over_runs
from ppo_jax.host.checkpoint import Checkpointer
from ppo_jax.host.loop import DIVERGED
from ppo_jax.host.sweep import plan
from ppo_jax.sweep import sweep


def params_close(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_each_run_of_a_sweep_equals_its_separate_run(tmp_path):
    base = small(total_timesteps=2 * small().steps_per_chunk, output_dir=str(tmp_path), num_devices=1)
    result = sweep(base, [0, 3], {"learning_rate": [1e-3, 1e-2]}, name="grid", log=lambda _: None)
    assert [(c.seed, c.learning_rate) for c in result.configs] == [(0, 1e-3), (3, 1e-3), (0, 1e-2), (3, 1e-2)]
    for cfg, run in zip(result.configs, result.runs, strict=True):
        alone = ppo_jax.train(cfg.replace(output_dir=None, run_name=None))
        params_close(jax.device_get(alone.state.params), run.state.params)
        assert int(run.state.iteration) == int(alone.state.iteration) == 6
        # an ordinary run directory: its own config, one row per iteration plus the start
        saved = ppo_jax.TrainConfig.load(run.run_dir / "config.json")
        assert (saved.seed, saved.learning_rate) == (cfg.seed, cfg.learning_rate)
        np.testing.assert_array_equal(run.metrics["iteration"], np.arange(7))
        loaded = ppo_jax.load(run.run_dir)
        assert leaves_equal(jax.device_get(loaded.state.params), run.state.params)
    # the two learning rates end in different places (the traced value reached each run)
    first = [jax.tree.leaves(r.state.params["policy"])[-1] for r in (result.runs[0], result.runs[2])]
    assert not np.allclose(*first, rtol=1e-3)
    sweep_dir = tmp_path / "grid"
    summary = (sweep_dir / "summary.md").read_text()
    for s in result.summaries:
        assert s.name in summary and f"{s.final_return:.1f}" in summary
    with (sweep_dir / "summary.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [float(r["learning_rate"]) for r in rows] == [1e-3, 1e-3, 1e-2, 1e-2]
    for r, run in zip(rows, result.runs, strict=True):
        assert float(r["final_return"]) == pytest.approx(float(run.metrics["eval/return"][-1]))
    group_line = next(line for line in summary.splitlines() if line.startswith("| 0.001 | 2 |"))
    finals = [s.final_return for s in result.summaries[:2]]
    assert f"{np.mean(finals):.1f} +- {np.std(finals):.1f}" in group_line
    assert (sweep_dir / "curves.png").stat().st_size > 10_000
    assert json.loads((sweep_dir / "sweep.json").read_text())["values"] == {"learning_rate": [1e-3, 1e-2]}


@pytest.mark.slow
def test_a_swept_kl_bound_stops_the_epochs_of_the_runs_that_have_one():
    """The base config has no KL bound (PPO's epochs then never stop, and the compiled step
    has no stopping branch); sweeping ``target_kl`` still stops each bounded run's epochs."""
    epochs, mbs = 4, 2
    base = small(update_epochs=epochs, num_minibatches=mbs, learning_rate=1e-2, output_dir=None, num_devices=1)
    assert base.target_kl is None
    result = sweep(base, [0], {"target_kl": [1e-9, 1e9]}, log=lambda _: None)
    tight, loose = (np.asarray(r.metrics["train/minibatch_updates"])[1:] for r in result.runs)
    np.testing.assert_array_equal(tight, mbs)  # one epoch, then stop
    np.testing.assert_array_equal(loose, epochs * mbs)


def test_settings_that_shape_the_program_are_refused():
    with pytest.raises(ValueError, match="num_envs shapes the compiled program"):
        plan(small(), [0], {"num_envs": [8, 16]})
    with pytest.raises(ValueError, match="not a setting"):
        plan(small(), [0], {"learning_rat": [1e-3]})
    with pytest.raises(ValueError, match="repeat a seed"):
        plan(small(), [1, 1])
    with pytest.raises(ValueError, match="clip_eps=0.1 is a setting of ppo"):
        plan(small("a2c"), [0], {"clip_eps": [0.1, 0.2]})


def test_a_diverging_run_is_marked_and_the_others_go_on(tmp_path):
    base = small(total_timesteps=3 * small().steps_per_chunk, output_dir=str(tmp_path), num_devices=1)
    logs: list[str] = []
    result = sweep(base, [0], {"learning_rate": [1e-3, 1e30]}, name="d", log=logs.append)
    good, bad = result.summaries
    assert good.diverged is None and np.isfinite(good.final_return) and good.env_steps == 9 * base.batch_size
    assert "non-finite" in bad.diverged and any("diverged" in line for line in logs)
    assert (bad.run_dir / DIVERGED).exists() and not (good.run_dir / DIVERGED).exists()
    assert "diverged: train/" in (tmp_path / "d" / "summary.md").read_text()
    # the diverged run logged nothing past the chunk that went bad
    assert bad.env_steps < good.env_steps


@pytest.mark.slow
def test_a_sweep_whose_first_run_diverged_resumes_at_the_other_runs_iteration(tmp_path):
    chunk = small().steps_per_chunk
    per_chunk = small().iterations_per_chunk
    base = small(total_timesteps=2 * chunk, output_dir=str(tmp_path), num_devices=1, checkpoint_every=per_chunk)
    quiet = dict(log=lambda _: None)
    first = sweep(base, [0], {"learning_rate": [1e30, 1e-3]}, name="r", **quiet)
    assert first.summaries[0].diverged and not first.summaries[1].diverged
    resumed = sweep(base.replace(total_timesteps=3 * chunk), resume=tmp_path / "r", **quiet)
    good = resumed.runs[1]
    np.testing.assert_array_equal(good.metrics["iteration"], np.arange(3 * per_chunk + 1))
    np.testing.assert_array_equal(good.metrics["env_steps"], np.arange(3 * per_chunk + 1) * base.batch_size)
    assert int(good.state.iteration) == 3 * per_chunk
    ckpt = Checkpointer(good.run_dir / "checkpoints")
    try:
        assert ckpt.latest_step() == 3 * per_chunk
        assert int(ckpt.restore(jax.device_get(good.state)).iteration) == 3 * per_chunk
    finally:
        ckpt.close()


@pytest.mark.slow
def test_resumed_sweep_equals_a_straight_one(tmp_path):
    chunk = small().steps_per_chunk
    base = small(total_timesteps=2 * chunk, output_dir=str(tmp_path), num_devices=1)
    quiet = dict(log=lambda _: None)
    straight = sweep(base, [0, 1], {"gamma": [0.9, 0.99]}, name="straight", **quiet)
    sweep(base.replace(total_timesteps=chunk), [0, 1], {"gamma": [0.9, 0.99]}, name="split", **quiet)
    resumed = sweep(base, resume=tmp_path / "split", **quiet)
    for a, b in zip(straight.runs, resumed.runs, strict=True):
        assert leaves_equal(a.state.params, b.state.params)
        np.testing.assert_array_equal(b.metrics["iteration"], np.arange(7))


def test_runs_are_grouped_under_the_vmap_limit():
    fn = lambda x, y: (jnp.sin(x) * y, x.sum())  # noqa: E731
    x, y = jnp.arange(24.0).reshape(6, 4), jnp.arange(6.0)[:, None]
    whole = over_runs(fn, 6, 6)(x, y)
    grouped = over_runs(fn, 6, 2)(x, y)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(grouped), strict=True):
        np.testing.assert_array_equal(a, b)
    assert largest_divisor(6, 4) == 3 and largest_divisor(7, 4) == 1


@pytest.mark.slow
def test_command_line_sweeps_and_refuses(tmp_path, subprocess_env):
    args = [
        *TINY_ARGS,
        "--seeds",
        "2",
        "--learning-rate",
        "1e-3",
        "3e-3",
        "--total-timesteps",
        "64",
        "--output-dir",
        str(tmp_path),
        "--name",
        "cli",
    ]
    out = subprocess.run(
        [sys.executable, "-m", "ppo_jax.sweep", *args], capture_output=True, text=True, env=subprocess_env, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert "| 0.003 | 2 |" in out.stdout
    assert len(list((tmp_path / "cli").glob("*/metrics.csv"))) == 4
    bad = subprocess.run(
        [sys.executable, "-m", "ppo_jax.sweep", *TINY_ARGS, "--num-envs", "8", "16"],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=300,
    )
    assert bad.returncode == 2 and "num_envs shapes the compiled program" in bad.stderr


@pytest.mark.slow
def test_a_wide_mjx_sweep_keeps_each_vmap_under_the_tasks_limit():
    """HalfCheetah on MJX (max_vmap 548): 8 runs of 512 envs over the host devices step their
    envs in groups small enough that runs x group stays within the limit in every vmap."""
    import envs

    cfg = ppo_jax.TrainConfig(
        env="halfcheetah", backend="mjx", num_envs=512, unroll_length=2, num_minibatches=2, output_dir=None
    )
    limit = envs.make("halfcheetah").max_vmap
    program = programs.build(cfg, 8)
    env = program.trainer.env
    while not hasattr(env, "group_size"):
        env = env.env
    per_device = 8 // len(program.devices)
    assert program.group == min(per_device, limit)
    assert program.group * env.group_size <= limit < program.group * 512
    # the largest divisor of 512 (a power of two) that fits beside the runs
    assert env.group_size == 2 ** int(np.log2(limit // program.group))
    assert program.trainer.config.num_envs == 512  # each run keeps its whole env batch
