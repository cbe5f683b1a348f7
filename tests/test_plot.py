"""Learning curves: grouping seeds, their mean and std against numpy on the logged rows,
the image, the command line, and bad input; on tiny PointMass runs and hand-written logs."""

from __future__ import annotations

import csv
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.image import imread

import ppo_jax
from ppo_jax import TrainConfig
from ppo_jax.plot import experiment_settings, group_seeds, load_curve, load_curves, main, plot, plot_groups

# Episodes of 8 steps end in every iteration of 8-step rollouts, so episode/return is logged in every row.
TINY = dict(
    num_envs=16,
    unroll_length=8,
    num_minibatches=2,
    update_epochs=2,
    episode_length=8,
    eval_every=1,
    num_eval_envs=8,
    progress=False,
)
BATCH = 16 * 8


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two seeds of one setting (with different chunk lengths and budgets, which do not change
    the experiment, so their evaluations fall at different env steps) and one run of another."""
    out = tmp_path_factory.mktemp("runs")
    settings = {
        "lr3_s0": dict(seed=0, iterations_per_chunk=2, total_timesteps=8 * BATCH),
        "lr3_s1": dict(seed=1, iterations_per_chunk=3, total_timesteps=9 * BATCH),
        "lr10_s0": dict(seed=0, iterations_per_chunk=2, total_timesteps=8 * BATCH, learning_rate=1e-2),
    }
    for name, kw in settings.items():
        ppo_jax.train(ppo_jax.preset("pointmass", output_dir=str(out), run_name=name, **TINY, **kw))
    return {name: out / name for name in settings}


def logged(run_dir: Path, metric: str, x: str) -> tuple[np.ndarray, np.ndarray]:
    """``(x, metric)`` of the rows of ``metrics.csv`` where the metric was logged, read with csv."""
    with (run_dir / "metrics.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r[metric] != ""]
    return np.array([float(r[x]) for r in rows]), np.array([float(r[metric]) for r in rows])


def expected_band(run_dirs: list[Path], metric: str, x: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid (every seed's x inside the range all cover), and the mean and std over seeds there."""
    data = [logged(d, metric, x) for d in run_dirs]
    lo, hi = max(xs[0] for xs, _ in data), min(xs[-1] for xs, _ in data)
    grid = np.array(sorted({v for xs, _ in data for v in xs if lo <= v <= hi}))
    at = np.array([np.interp(grid, xs, ys) for xs, ys in data])
    return grid, at.mean(axis=0), at.std(axis=0)


def test_seeds_of_one_setting_fall_together(runs):
    groups = group_seeds(load_curves([runs["lr3_s0"], runs["lr10_s0"], runs["lr3_s1"]]))
    assert [[c.name for c in g.curves] for g in groups] == [["lr3_s0", "lr3_s1"], ["lr10_s0"]]
    assert [g.label for g in groups] == ["learning_rate=0.003", "learning_rate=0.01"]
    assert groups[0].seeds == (0, 1)


@pytest.mark.filterwarnings("ignore:the seeds .* cover no common range of wall time")  # runs of 0.1 s
@pytest.mark.parametrize("metric", ["eval/return", "episode/return"])
def test_group_mean_and_std_match_numpy_on_the_logged_rows(runs, metric):
    seeds = [runs["lr3_s0"], runs["lr3_s1"]]
    (group, single) = group_seeds(load_curves([*seeds, runs["lr10_s0"]], metric))
    grid, mean, std = expected_band(seeds, metric, "env_steps")
    np.testing.assert_array_equal(group.steps.x, grid)
    np.testing.assert_allclose(group.steps.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(group.steps.std, std, rtol=1e-12, atol=1e-12)
    assert group.steps.x[-1] == 8 * BATCH  # the common range ends where the shorter seed does
    assert np.all(group.steps.std[1:] > 0)  # two seeds differ after the start
    # a run of its own: its rows themselves, no spread
    xs, ys = logged(runs["lr10_s0"], metric, "env_steps")
    np.testing.assert_array_equal(single.steps.x, xs)
    np.testing.assert_allclose(single.steps.mean, ys)
    np.testing.assert_array_equal(single.steps.std, 0.0)


def test_evaluations_at_different_steps_are_interpolated(runs):
    """Chunks of 2 and 3 iterations evaluate at different steps; the grid holds both seeds'."""
    (group,) = group_seeds(load_curves([runs["lr3_s0"], runs["lr3_s1"]]))
    s0, _ = logged(runs["lr3_s0"], "eval/return", "env_steps")
    s1, _ = logged(runs["lr3_s1"], "eval/return", "env_steps")
    assert set(group.steps.x) - set(s0) and set(group.steps.x) - set(s1)  # each seed interpolated somewhere
    grid, mean, std = expected_band([runs["lr3_s0"], runs["lr3_s1"]], "eval/return", "wall_s")
    np.testing.assert_array_equal(group.wall.x, grid)
    np.testing.assert_allclose(group.wall.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(group.wall.std, std, rtol=1e-12, atol=1e-12)


def colour_pixels(image: np.ndarray, colour: str) -> int:
    return int(np.sum(np.all(np.abs(image[..., :3] - np.array(to_rgb(colour))) < 0.02, axis=-1)))


def test_png_is_an_image_with_both_curves(runs, tmp_path):
    groups = group_seeds(load_curves(list(runs.values())))
    path = plot_groups(groups, tmp_path / "sub" / "curves.png", title="pointmass")
    assert path == tmp_path / "sub" / "curves.png"
    image = imread(path)
    assert image.shape == (450, 1200, 4)  # 12 x 4.5 inches at 100 dpi
    background = np.all(image[..., :3] > 0.99, axis=-1)
    assert 0.01 < 1 - background.mean() < 0.5
    assert colour_pixels(image, "C0") > 100 and colour_pixels(image, "C1") > 100  # a line per group


def test_one_run_defaults_to_curves_png_in_its_directory(runs):
    path = plot(runs["lr10_s0"], metric="episode/return")
    assert path == runs["lr10_s0"] / "curves.png" and imread(path).shape == (450, 1200, 4)
    with pytest.raises(ValueError, match="2 run directories: pass --output"):
        plot([runs["lr3_s0"], runs["lr3_s1"]])


def cli(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ppo_jax.plot", *args], capture_output=True, text=True, env=env, timeout=300
    )


def test_cli_writes_the_image(runs, tmp_path, subprocess_env):
    output = tmp_path / "all.png"
    out = cli([*map(str, runs.values()), "--output", str(output), "--title", "T"], subprocess_env)
    assert out.returncode == 0, out.stderr
    assert f"wrote {output}" in out.stdout
    assert imread(output).shape == (450, 1200, 4)


def test_cli_unknown_metric_lists_the_available_ones(runs, subprocess_env):
    out = cli([str(runs["lr3_s0"]), "--metric", "eval/retrun"], subprocess_env)
    assert out.returncode == 2
    assert "error: metric 'eval/retrun' is not in" in out.stderr
    assert "available: " in out.stderr and "eval/return" in out.stderr and "train/loss" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.fixture
def broken(runs, tmp_path) -> dict[str, Path]:
    no_metrics, no_config = tmp_path / "no_metrics", tmp_path / "no_config"
    no_metrics.mkdir()
    shutil.copy(runs["lr3_s0"] / "config.json", no_metrics / "config.json")
    no_config.mkdir()
    shutil.copy(runs["lr3_s0"] / "metrics.csv", no_config / "metrics.csv")
    return {"no_metrics": no_metrics, "no_config": no_config}


@pytest.mark.parametrize(
    "args,message",
    [
        (["{no_metrics}"], "has no metrics.csv"),
        (["{no_config}"], r"is not a run directory \(config.json is missing\)"),
        (["{lr3_s0}", "{lr3_s1}"], "2 run directories: pass --output FILE.png"),
        (["{lr3_s0}", "{lr3_s0}", "--output", "x.png"], "is given twice"),
        (["{lr3_s0}", "--output", "curves.bmpx"], "unknown image format; end the name with one of .*png"),
        ([], "no run directories given"),
    ],
)
def test_bad_input_is_an_error_without_traceback(runs, broken, args, message, capsys):
    dirs = {**{k: str(v) for k, v in runs.items()}, **{k: str(v) for k, v in broken.items()}}
    assert main([a.format(**dirs) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert re.search(message, err), err


# --------------------------------------------------------------------------- hand-written run directories


def fake_run(
    root: Path,
    name: str,
    wall: list[float],
    values: list[float],
    env: str = "pointmass",
    algo: str = "ppo",
    layout: str = "cpu",
    **config,
) -> Path:
    """A run directory with a preset's config and a metrics.csv of one row per 100 env steps."""
    run_dir = root / name
    run_dir.mkdir()
    cfg = ppo_jax.preset(env, algo, layout, output_dir=str(root), run_name=name, **config)
    (run_dir / "config.json").write_text(cfg.to_json())
    with (run_dir / "metrics.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["iteration", "env_steps", "wall_s", "episode/return", "eval/return"])
        for i, (w, v) in enumerate(zip(wall, values, strict=True)):
            writer.writerow([i, 100 * i, w, v, v if i % 2 == 0 else ""])
    return run_dir


def test_ignored_fields_are_the_ones_that_do_not_change_the_experiment():
    a = TrainConfig(env="pointmass")
    same = a.replace(
        seed=3, run_name="x", output_dir="elsewhere", progress=False, eval_every=2, num_eval_envs=5, num_devices=1
    )
    assert experiment_settings(a) == experiment_settings(same)
    assert experiment_settings(a) == experiment_settings(a.replace(total_timesteps=10))
    annealed = a.replace(anneal_lr=True)
    assert experiment_settings(annealed) != experiment_settings(annealed.replace(total_timesteps=10))
    for change in (dict(gamma=0.9), dict(algo="trpo"), dict(backend="native"), dict(episode_length=5)):
        assert experiment_settings(a) != experiment_settings(a.replace(**change)), change


def test_mixed_tasks_and_algorithms_are_labelled(tmp_path):
    wall, values = [0.0, 1.0, 2.0], [1.0, 2.0, 3.0]
    dirs = [
        fake_run(tmp_path, "pm_ppo", wall, values),
        fake_run(tmp_path, "pm_trpo", wall, values, algo="trpo"),
        fake_run(tmp_path, "hop_ppo", wall, values, env="hopper"),
    ]
    # the presets of trpo and of hopper differ from ppo's on pointmass in many settings; none is listed
    groups = group_seeds(load_curves(dirs))
    assert [g.label for g in groups] == ["algo=ppo, env=pointmass", "algo=trpo, env=pointmass", "algo=ppo, env=hopper"]
    ppo, trpo = groups[0].settings, groups[1].settings
    assert {k for k in ppo if ppo[k] != trpo[k]} > {"algo", "learning_rate", "num_minibatches"}
    # a setting off its preset is named, with each group's value
    tuned = fake_run(tmp_path, "hop_ppo_lr", wall, values, env="hopper", learning_rate=1e-2)
    labels = [g.label for g in group_seeds(load_curves([dirs[2], tuned]))]
    assert labels == ["learning_rate=0.0003", "learning_rate=0.01"]
    path = plot(dirs, output=tmp_path / "mixed.png")
    assert imread(path).shape == (450, 1200, 4)


def test_the_layouts_of_a_preset_are_labelled_by_name(tmp_path):
    """The CPU and the parallel preset of one task differ in a dozen settings; the legend names
    the layouts instead, whatever the backend; a layout with a setting changed is not one."""
    wall, values = [0.0, 1.0, 2.0], [1.0, 2.0, 3.0]
    cpu = fake_run(tmp_path, "cpu", wall, values, env="hopper", backend="native")
    wide = fake_run(tmp_path, "wide", wall, values, env="hopper", layout="parallel", backend="native")
    labels = [g.label for g in group_seeds(load_curves([cpu, wide]))]
    assert labels == ["cpu preset, 8 envs", "parallel preset, 2048 envs"]
    tuned = fake_run(tmp_path, "tuned", wall, values, env="hopper", layout="parallel", learning_rate=1e-3)
    labels = [g.label for g in group_seeds(load_curves([cpu, tuned]))]
    assert "preset" not in labels[1] and "learning_rate=0.001" in labels[1] and "num_envs=2048" in labels[1]


def test_wall_time_adds_resumed_segments_and_merges_a_chunks_rows(tmp_path):
    # rows 3-4 were logged by a resumed process, whose clock started again at zero
    resumed = fake_run(tmp_path, "resumed", [0.0, 1.0, 2.0, 0.5, 1.5], [1.0, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_allclose(load_curve(resumed, "episode/return").wall_s, [0.0, 1.0, 2.0, 2.5, 3.5])
    np.testing.assert_allclose(load_curve(resumed, "eval/return").wall_s, [0.0, 2.0, 3.5])
    # every row of a chunk has the chunk's wall time: one point, their mean
    chunks = fake_run(tmp_path, "chunks", [0.0, 1.0, 1.0, 2.0, 2.0], [0.0, 1.0, 3.0, 5.0, 7.0])
    (group,) = group_seeds([load_curve(chunks, "episode/return")])
    np.testing.assert_array_equal(group.wall.x, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(group.wall.mean, [0.0, 2.0, 6.0])
    assert group.label == "chunks"


def test_seeds_without_common_wall_time_leave_that_panel(tmp_path):
    fast = fake_run(tmp_path, "fast", [0.0, 0.1, 0.2], [1.0, 2.0, 3.0], seed=0)
    slow = fake_run(tmp_path, "slow", [5.0, 6.0, 7.0], [1.0, 2.0, 3.0], seed=1)
    curves = load_curves([fast, slow], "episode/return")
    with pytest.warns(UserWarning, match="cover no common range of wall time"):
        (group,) = group_seeds(curves)
    assert group.wall.x.size == 0 and group.steps.x.size == 3
    assert imread(plot_groups([group], tmp_path / "x.png")).shape == (450, 1200, 4)
