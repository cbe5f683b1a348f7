"""Exporting the deterministic policy as a jax.export artefact: loaded and called with jax
alone (in a fresh process), equal to the run's own policy, from the API and the command line."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import SMALL as TRAINER_SMALL
from conftest import TINY_CONFIG  # test_evaluate's halfcheetah shapes: the chunk comes from the compilation cache

import ppo_jax
from ppo_jax import CheckpointError, TrainConfig
from ppo_jax.core.trainer import make_train
from ppo_jax.host.logs import MetricsError
from ppo_jax.host.result import deterministic_policy

# test_trainer's SMALL shapes (the compiled chunk is shared through the compilation cache), 4 chunks.
SMALL = {**TRAINER_SMALL, "total_timesteps": 16 * 8 * 3 * 4}
BATCHES = (1, 7, 64)
TIGHT = dict(rtol=1e-6, atol=1e-6)

#: Runs in a fresh interpreter: loads the artefacts with jax alone, calls them, and runs
#: the metadata's loading snippet as written; prints the training-side modules it imported.
LOADER = """
import json, sys
import jax, numpy as np
args = json.loads(sys.argv[1])
obs = np.load(args["obs"])
out = {}
for name, path in args["artefacts"].items():
    policy = jax.export.deserialize(bytearray(open(path, "rb").read()))
    for n in args["batches"]:
        out[f"{name}_{n}"] = np.asarray(policy.call(obs[:n]))
snippet = {}
exec("\\n".join(args["snippet"]), snippet)
out["snippet"] = np.asarray(snippet["actions"])
np.savez(args["out"], **out)
print(json.dumps([m for m in ("ppo_jax", "envs", "flax", "optax", "mujoco") if m in sys.modules]))
"""


@pytest.fixture(scope="module")
def pointmass_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    return ppo_jax.train(TrainConfig(**{**SMALL, "output_dir": str(out), "run_name": "pm"}))


@pytest.fixture(scope="module")
def exported(pointmass_run) -> Path:
    """The run's policy at the default path."""
    return ppo_jax.export(pointmass_run)


@pytest.fixture(scope="module")
def saturated(pointmass_run, tmp_path_factory):
    """The run with its policy's parameters scaled up, so that the action box's clip is active;
    and that policy's artefact."""
    params = dict(pointmass_run.state.params)
    params["policy"] = jax.tree.map(lambda x: 100.0 * x, params["policy"])
    state = pointmass_run.state.replace(params=params)
    result = dataclasses.replace(
        pointmass_run, state=state, policy=deterministic_policy(make_train(pointmass_run.config), state)
    )
    return result, ppo_jax.export(result, tmp_path_factory.mktemp("saturated") / "saturated.jax")


def stats_of(result) -> tuple[np.ndarray, np.ndarray]:
    stats = jax.device_get(result.state.obs_stats)
    return np.asarray(stats.mean), np.sqrt(np.asarray(stats.m2) / np.asarray(stats.count))


def observations(result, n: int = 64) -> np.ndarray:
    """``[n, obs_size]`` observations whose normalised values spread over ``(-15, 15)``:
    about a third beyond the normaliser's clip at 10."""
    mean, std = stats_of(result)
    z = np.random.default_rng(0).uniform(-15.0, 15.0, (n, mean.size))
    return (mean + std * z).astype(np.float32)


def test_training_moved_the_normaliser(pointmass_run):
    mean, std = stats_of(pointmass_run)
    assert pointmass_run.config.normalize_observations
    assert float(pointmass_run.state.obs_stats.count) == pointmass_run.env_steps
    assert np.all(np.abs(mean) > 1e-4) and np.all(np.abs(std - 1.0) > 0.05)


def test_artefact_runs_with_jax_alone_and_matches_the_runs_policy(
    pointmass_run, exported, saturated, tmp_path, subprocess_env
):
    result_sat, path_sat = saturated
    obs = observations(pointmass_run)
    mean, std = stats_of(pointmass_run)
    z = np.abs((obs - mean) / std)
    assert (z > 10).any() and (z < 10).any()  # the normaliser's clip is hit, and not everywhere
    np.save(tmp_path / "obs.npy", obs)
    meta = json.loads(ppo_jax.export.metadata_path(exported).read_text())
    args = {
        "obs": str(tmp_path / "obs.npy"),
        "artefacts": {"trained": str(exported), "saturated": str(path_sat)},
        "batches": list(BATCHES),
        "snippet": meta["load"],
        "out": str(tmp_path / "actions.npz"),
    }
    out = subprocess.run(
        [sys.executable, "-c", LOADER, json.dumps(args)],
        capture_output=True,
        text=True,
        env=subprocess_env,
        cwd=exported.parent,  # the snippet opens the artefact by its file name
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []  # none of the training side was imported
    actions = dict(np.load(tmp_path / "actions.npz"))
    for name, result in (("trained", pointmass_run), ("saturated", result_sat)):
        for n in BATCHES:
            got = actions[f"{name}_{n}"]
            assert got.shape == (n, 2) and got.dtype == np.float32
            np.testing.assert_allclose(got, result.policy(obs[:n]), **TIGHT)
            assert np.all(got >= -1.0) and np.all(got <= 1.0)
    sat = actions["saturated_64"]
    assert (np.abs(sat) == 1.0).any() and (np.abs(sat) < 1.0).any()  # the box's clip is active, not everywhere
    np.testing.assert_allclose(actions["snippet"], pointmass_run.policy(np.zeros((1, 4))), **TIGHT)


def test_metadata_describes_the_run(pointmass_run, exported):
    assert exported == pointmass_run.run_dir / "policy.jax"
    meta = json.loads((pointmass_run.run_dir / "policy.jax.json").read_text())
    assert meta["task"] == "pointmass" and meta["gymnasium_id"] is None
    assert (meta["obs_size"], meta["action_size"]) == (4, 2)
    assert meta["action_low"] == [-1.0, -1.0] and meta["action_high"] == [1.0, 1.0]
    assert meta["algorithm"] == "ppo" and meta["env_steps"] == pointmass_run.env_steps == SMALL["total_timesteps"]
    assert meta["jax_version"] == jax.__version__ and meta["platforms"] == ["cpu", "cuda"]
    assert meta["input"] == {"shape": ["N", 4], "dtype": "float32"} and meta["file"] == "policy.jax"
    assert len(meta["load"]) == 3 and "jax.export.deserialize" in meta["load"][1]


def test_load_policy_takes_batches_and_single_observations(pointmass_run, exported):
    policy = ppo_jax.export.load_policy(exported)
    obs = observations(pointmass_run, 7)
    np.testing.assert_allclose(policy(obs), pointmass_run.policy(obs), **TIGHT)
    single = policy(obs[0].astype(np.float64))
    assert single.shape == (2,)
    np.testing.assert_allclose(single, pointmass_run.policy(obs[0]), **TIGHT)
    raw = jax.export.deserialize(bytearray(exported.read_bytes()))
    with pytest.raises(ValueError, match="Rank mismatch"):  # the artefact itself takes [N, obs_size] only
        raw.call(obs[0])


def test_cli_writes_the_artefact(pointmass_run, tmp_path, subprocess_env):
    target = tmp_path / "new" / "pm.jax"
    out = subprocess.run(
        [sys.executable, "-m", "ppo_jax.export", str(pointmass_run.run_dir), "--output", str(target)],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert f"wrote {target}" in out.stdout
    assert json.loads((tmp_path / "new" / "pm.jax.json").read_text())["file"] == "pm.jax"
    obs = observations(pointmass_run, 7)
    np.testing.assert_allclose(ppo_jax.export.load_policy(target)(obs), pointmass_run.policy(obs), **TIGHT)


def test_bad_inputs(pointmass_run, tmp_path):
    with pytest.raises(FileNotFoundError, match="is not a run directory"):
        ppo_jax.export(tmp_path / "nothing")
    no_checkpoint = tmp_path / "fresh"
    no_checkpoint.mkdir()
    shutil.copy(pointmass_run.run_dir / "config.json", no_checkpoint)
    with pytest.raises(CheckpointError, match=r"no checkpoint in .*fresh .*was the run saved"):
        ppo_jax.export(no_checkpoint)
    with pytest.raises(CheckpointError, match=r"no checkpoint in .*fresh .*was the run saved"):
        ppo_jax.evaluate(no_checkpoint, backend="mjx")
    assert [p.name for p in no_checkpoint.iterdir()] == ["config.json"]  # reading it created no checkpoints/
    with pytest.raises(OSError, match="is a directory"):
        ppo_jax.export(pointmass_run, tmp_path)
    (tmp_path / "file").write_text("")
    with pytest.raises(OSError, match="cannot write the policy to"):
        ppo_jax.export(pointmass_run, tmp_path / "file" / "policy.jax")
    with pytest.raises(ValueError, match="no run directory; pass the output path"):
        ppo_jax.export(dataclasses.replace(pointmass_run, run_dir=None))
    with pytest.raises(ValueError, match="choose one or more of cpu, cuda, rocm, tpu"):
        ppo_jax.export(pointmass_run, tmp_path / "gpu.jax", platforms=("cpu", "gpu"))


def listing(root: Path) -> dict[str, tuple[int, int] | str]:
    """Every file under ``root`` with its size and modification time; directories by name."""
    return {
        str(p.relative_to(root)): "dir" if p.is_dir() else (p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
    }


def test_reading_a_run_creates_nothing_in_it_and_needs_no_metrics(pointmass_run, tmp_path):
    run = tmp_path / "pm"
    shutil.copytree(pointmass_run.run_dir, run, ignore=shutil.ignore_patterns("policy.jax*"))
    (run / "metrics.csv").write_bytes(b"\xff\x00 not a metrics file\n")
    with pytest.raises(MetricsError):  # a load that reads the metrics refuses these
        ppo_jax.load(run)
    before = listing(run)
    path = ppo_jax.export(run)
    score = ppo_jax.evaluate(run, episodes=2, backend="mjx")
    after = listing(run)
    assert set(after) - set(before) == {"policy.jax", "policy.jax.json"}
    assert {k: after[k] for k in before} == before  # nothing else created, changed or removed
    obs = observations(pointmass_run, 7)
    np.testing.assert_allclose(ppo_jax.export.load_policy(path)(obs), pointmass_run.policy(obs), **TIGHT)
    reference = ppo_jax.evaluate(pointmass_run, episodes=2, backend="mjx")  # the run's own state, in memory
    np.testing.assert_array_equal(score.returns, reference.returns)


def test_an_existing_policy_is_replaced_only_when_asked(pointmass_run, exported, tmp_path, monkeypatch):
    kept = exported.read_bytes()
    with pytest.raises(FileExistsError) as info:
        ppo_jax.export(pointmass_run)  # the default path, which the `exported` fixture wrote
    assert str(info.value) == f"{exported} exists; pass --overwrite to replace it, or --output another path"
    assert exported.read_bytes() == kept
    target = tmp_path / "p.jax"
    ppo_jax.export.metadata_path(target).write_text("{}")  # the description alone is not overwritten either
    with pytest.raises(FileExistsError, match=r"p\.jax\.json exists; pass --overwrite"):
        ppo_jax.export(pointmass_run, target)
    assert not target.exists() and ppo_jax.export.metadata_path(target).read_text() == "{}"
    target.write_bytes(b"an older artefact")
    with monkeypatch.context() as m:  # the disk fills up while the new artefact is flushed
        m.setattr("ppo_jax.host.files.os.fsync", lambda fd: (_ for _ in ()).throw(OSError(28, "No space left")))
        with pytest.raises(OSError, match=rf"cannot write {target}: No space left"):
            ppo_jax.export(pointmass_run, target, overwrite=True)
    assert target.read_bytes() == b"an older artefact"  # written beside it and renamed: the old one is whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.jax", "p.jax.json"]  # no temporary file left
    assert ppo_jax.export(pointmass_run, target, overwrite=True) == target
    assert json.loads(ppo_jax.export.metadata_path(target).read_text())["file"] == "p.jax"
    obs = observations(pointmass_run, 7)
    np.testing.assert_allclose(ppo_jax.export.load_policy(target)(obs), pointmass_run.policy(obs), **TIGHT)


def test_cli_refuses_to_overwrite_without_the_flag(pointmass_run, tmp_path, subprocess_env):
    target = tmp_path / "p.jax"
    target.write_bytes(b"an older artefact")
    cmd = [sys.executable, "-m", "ppo_jax.export", str(pointmass_run.run_dir), "--output", str(target)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=subprocess_env, timeout=300)
    assert out.returncode == 2 and out.stderr == (
        f"error: {target} exists; pass --overwrite to replace it, or --output another path\n"
    )
    assert target.read_bytes() == b"an older artefact"
    out = subprocess.run([*cmd, "--overwrite"], capture_output=True, text=True, env=subprocess_env, timeout=300)
    assert out.returncode == 0, out.stderr
    obs = observations(pointmass_run, 7)
    np.testing.assert_allclose(ppo_jax.export.load_policy(target)(obs), pointmass_run.policy(obs), **TIGHT)


@pytest.mark.parametrize("case", ["missing run", "unwritable output"])
def test_cli_errors(case, pointmass_run, tmp_path, subprocess_env):
    (tmp_path / "file").write_text("")
    argv = (
        [str(tmp_path / "nothing")]
        if case == "missing run"
        else [str(pointmass_run.run_dir), "--output", str(tmp_path / "file" / "x.jax")]
    )
    out = subprocess.run(
        [sys.executable, "-m", "ppo_jax.export", *argv],
        capture_output=True,
        text=True,
        env=subprocess_env,
        timeout=120,
    )
    expected = "is not a run directory" if case == "missing run" else "cannot write the policy to"
    assert out.returncode == 2 and out.stderr.startswith("error: ") and expected in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.slow
def test_halfcheetah_policy(tmp_path):
    cfg = TrainConfig(
        env="halfcheetah", episode_length=20, num_eval_envs=2, output_dir=str(tmp_path), run_name="hc", **TINY_CONFIG
    )
    result = ppo_jax.train(cfg)
    path = ppo_jax.export(tmp_path / "hc", tmp_path / "hc.jax")
    meta = json.loads((tmp_path / "hc.jax.json").read_text())
    assert meta["gymnasium_id"] == "HalfCheetah-v5" and (meta["obs_size"], meta["action_size"]) == (17, 6)
    obs = np.random.default_rng(1).normal(size=(5, 17)).astype(np.float32)
    np.testing.assert_allclose(ppo_jax.export.load_policy(path)(obs), result.policy(obs), **TIGHT)
