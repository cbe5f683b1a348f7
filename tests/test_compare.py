"""The comparison experiment (``ppo_jax.compare --quick``) on native Hopper: the table and
plots it writes, a (task, algorithm) that fails while the others go on, and a second
start that skips what finished and retries what failed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ppo_jax.compare import CompareArgs, compare, experiment_config


def test_sb3_settings_are_the_published_ones():
    ppo = experiment_config("hopper", "ppo", "sb3")
    assert ppo.batch_size == 2048 and ppo.minibatch_size == 64 and ppo.update_epochs == 10
    assert (ppo.learning_rate, ppo.gamma, ppo.total_timesteps) == (3e-4, 0.99, 1_000_000)
    a2c = experiment_config("hopper", "a2c", "sb3")
    assert (a2c.learning_rate, a2c.unroll_length, a2c.total_timesteps) == (7e-4, 5, 1_000_000)
    trpo = experiment_config("hopper", "trpo", "sb3")
    assert (trpo.learning_rate, trpo.batch_size, trpo.minibatch_size) == (1e-3, 2048, 128)
    with pytest.raises(ValueError, match="'sb3' or 'tuned'"):
        experiment_config("hopper", "ppo", "zoo")


@pytest.mark.slow
def test_quick_experiment_fails_soft_skips_and_retries(tmp_path):
    args = CompareArgs(tasks=("hopper",), algos=("ppo", "a2c"), seeds=2, quick=True, output_dir=str(tmp_path))
    # A sweep left corrupt by an earlier crash: that entry fails, the other one runs.
    (tmp_path / "hopper_a2c").mkdir()
    (tmp_path / "hopper_a2c" / "sweep.json").write_text("{not json")
    logs: list[str] = []
    entries = compare(args, log=logs.append)
    assert [e.algo for e in entries] == ["ppo", "a2c"]
    assert entries[0].status == "finished" and entries[1].status.startswith("failed: JSONDecodeError")
    assert (tmp_path / "hopper_a2c" / "FAILED").exists()
    table = (tmp_path / "results.md").read_text()
    assert "| hopper | a2c |" in table and "failed: JSONDecodeError" in table

    # Started again: the finished entry is skipped (its scores are not recomputed), the failed one retried.
    (tmp_path / "hopper_a2c" / "sweep.json").unlink()
    score_files = sorted((tmp_path / "hopper_ppo").glob("*/score.json"))
    assert len(score_files) == 2
    stamps = [p.stat().st_mtime_ns for p in score_files]
    logs.clear()
    entries = compare(args, log=logs.append)
    assert any("hopper ppo: finished earlier, skipped" in line for line in logs)
    assert [p.stat().st_mtime_ns for p in score_files] == stamps
    assert [e.status for e in entries] == ["finished", "finished"]
    assert not (tmp_path / "hopper_a2c" / "FAILED").exists()

    # The table holds each seed's Gymnasium score and their mean +- std.
    table = (tmp_path / "results.md").read_text()
    for e in entries:
        scores = [
            json.loads(p.read_text())["mean_return"]
            for p in sorted((tmp_path / f"hopper_{e.algo}").glob("*/score.json"))
        ]
        assert len(scores) == 2 and np.allclose(sorted(scores), sorted(e.scores))
        row = next(line for line in table.splitlines() if line.startswith(f"| hopper | {e.algo} |"))
        assert f"{np.mean(e.scores):.1f} +- {np.std(e.scores):.1f}" in row
        assert f"{e.env_steps:,}" in row
    assert "2,609.0 (Tianshou)" in table  # the published figure beside PPO
    assert (tmp_path / "hopper.png").stat().st_size > 10_000
    assert any("about" in line and "left in the experiment" in line for line in logs)


def test_tasks_are_named_or_ids_of_gymnasiums_and_others_are_refused(tmp_path):
    with pytest.raises(ValueError, match="pointmass.*no Gymnasium twin.*ant, halfcheetah"):
        compare(CompareArgs(tasks=("Walker2d-v5", "pointmass"), quick=True, output_dir=str(tmp_path)))
    with pytest.raises(ValueError, match="unknown task 'Walker2d-v3'.*Gymnasium's Walker2d-v5"):
        compare(CompareArgs(tasks=("Walker2d-v3",), quick=True, output_dir=str(tmp_path)))
