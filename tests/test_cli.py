"""The command line in a subprocess: a tiny run, resume, and bad input."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import TINY_ARGS, cli

from ppo_jax.host.logs import read_metrics


def test_tiny_run_writes_the_run_directory_and_resumes(tmp_path, subprocess_env):
    out = cli(
        [*TINY_ARGS, "--total-timesteps", "128", "--output-dir", str(tmp_path), "--run-name", "tiny"], subprocess_env
    )
    assert out.returncode == 0, out.stderr
    run = tmp_path / "tiny"
    assert "first evaluation return" in out.stdout
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["num_envs"] == 8 and cfg["env"] == "pointmass"
    m = read_metrics(run)
    np.testing.assert_array_equal(m["iteration"], np.arange(0, 3))  # start row + 2 iterations
    assert np.all(np.isfinite(m["train/loss"][1:]))
    assert list((run / "tb").iterdir()), "no TensorBoard events"
    assert (run / "checkpoints" / "2").is_dir()

    out = cli(["--resume", str(run), "--total-timesteps", "256"], subprocess_env)
    assert out.returncode == 0, out.stderr
    assert "resumed" in out.stdout
    np.testing.assert_array_equal(read_metrics(run)["iteration"], np.arange(0, 5))
    assert (run / "checkpoints" / "4").is_dir()


@pytest.mark.parametrize(
    "args,pattern",
    [
        (["--env", "nosuchtask"], "unknown task .nosuchtask.. The tasks are .*halfcheetah"),
        (
            ["--env", "pointmass", "--num-envs", "10", "--unroll-length", "3", "--num-minibatches", "4"],
            "not divisible by num_minibatches=4; try",
        ),
        (["--resume", "/nonexistent/run"], "no run there"),
        (["--env", "pointmass", "--gamma", "2"], r"gamma=2.0 must be in \[0, 1\]"),
        (["--env", "pointmass", "--algo", "sarsa"], "algo='sarsa' is not an algorithm; available: ppo, a2c, trpo"),
        (
            ["--env", "pointmass", "--algo", "a2c", "--clip-eps", "0.1"],
            "clip_eps=0.1 is a setting of ppo, not of algo='a2c'",
        ),
        (
            ["--env", "pointmass", "--algo", "trpo", "--target-kl", "0"],
            "target_kl=0.0 is TRPO's KL bound and must be > 0",
        ),
        (["--env", "pointmass", "--learning-rate", "inf"], "learning_rate=inf must be a finite number"),
        (["--env", "pointmass", "--init-log-std", "nan"], "init_log_std=nan must be a finite number"),
    ],
)
def test_bad_input_exits_nonzero_with_a_message_and_no_traceback(args, pattern, capsys):
    from ppo_jax.train import main

    assert main(args) == 2  # in this process: an exception escaping main would fail the test
    err = capsys.readouterr().err
    assert re.search(pattern, err) and "Traceback" not in err, err


@pytest.mark.parametrize(
    "kwargs,pattern",
    [
        (["dt", "abc"], r"env_kwargs \{'dt': 'abc'\}: task 'pointmass' takes a number for option dt \(default 0.1\)"),
        (["speed", "2"], r"env_kwargs \{'speed': 2\}: task 'pointmass' has no option speed; its options are: dt"),
    ],
)
def test_a_bad_env_kwargs_option_is_refused_before_the_run_directory(kwargs, pattern, tmp_path, capsys):
    from ppo_jax.train import main

    assert main([*TINY_ARGS, "--env-kwargs", *kwargs, "--output-dir", str(tmp_path / "runs"), "--run-name", "r"]) == 2
    err = capsys.readouterr().err
    assert re.search(pattern, err) and "Traceback" not in err, err
    assert not (tmp_path / "runs").exists()


def test_a_true_or_false_option_takes_true_or_false_and_no_word():
    """``--env-kwargs OPTION False`` reaches the task as False (the word 'False' would be truthy
    in its constructor: HalfCheetah would keep x in its observation, 18 numbers instead of 17)."""
    import envs
    from ppo_jax.train import parse

    option = "exclude_current_positions_from_observation"
    argv = ["--env", "halfcheetah", "--backend", "native", "--env-kwargs", option]
    cfg = parse([*argv, "False"], log=lambda _: None)
    assert cfg.env_kwargs == {option: False}
    assert envs.make("halfcheetah", backend="native", **cfg.env_kwargs).observation_size == 18
    for word in ("maybe", "false"):
        with pytest.raises(
            ValueError, match=rf"takes True or False for option {option} \(default True\), not '{word}'"
        ):
            parse([*argv, word], log=lambda _: None)


def test_bad_input_from_a_shell_exits_2_with_the_message_alone(subprocess_env):
    out = cli(["--env", "nosuchtask"], subprocess_env, timeout=120)
    assert out.returncode == 2
    assert out.stderr.startswith("error: ") and "Traceback" not in out.stderr, out.stderr


def test_existing_run_directory_is_not_overwritten(tmp_path, subprocess_env):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "metrics.csv").write_text("precious")
    out = cli(
        [*TINY_ARGS, "--total-timesteps", "64", "--output-dir", str(tmp_path), "--run-name", "taken"], subprocess_env
    )
    assert out.returncode == 2 and "--resume" in out.stderr and "Traceback" not in out.stderr
    assert (tmp_path / "taken" / "metrics.csv").read_text() == "precious"


@pytest.mark.slow
def test_trpo_from_the_command_line_takes_its_preset_and_resumes(tmp_path, subprocess_env):
    args = ["--env", "pointmass", "--algo", "trpo", "--num-envs", "8", "--iterations-per-chunk", "2"]
    args += ["--num-eval-envs", "4", "--progress", "False", "--output-dir", str(tmp_path), "--run-name", "t"]
    out = cli([*args, "--total-timesteps", "256"], subprocess_env)
    assert out.returncode == 0, out.stderr
    cfg = json.loads((tmp_path / "t" / "config.json").read_text())
    # TRPO's preset (32 steps per env, 10 value epochs), with our flags on top.
    assert (cfg["algo"], cfg["num_envs"], cfg["unroll_length"], cfg["update_epochs"]) == ("trpo", 8, 32, 10)
    assert cfg["clip_eps"] is None and cfg["target_kl"] == 0.01
    m = read_metrics(tmp_path / "t")
    assert np.all(m["train/kl"][1:] <= 0.01) and "train/line_search_accepted" in m
    out = cli(["--resume", str(tmp_path / "t"), "--total-timesteps", "1024", "--target-kl", "0.005"], subprocess_env)
    assert out.returncode == 0, out.stderr
    assert "new values: target_kl 0.01 -> 0.005" in out.stdout
    m = read_metrics(tmp_path / "t")
    np.testing.assert_array_equal(m["iteration"], np.arange(0, 5))
    assert np.all(m["train/kl"][3:] <= 0.005)
    out = cli(["--resume", str(tmp_path / "t"), "--algo", "ppo"], subprocess_env)
    assert out.returncode == 2 and "--algo ppo differs from the resumed run's algo 'trpo'" in out.stderr


@pytest.mark.slow
def test_wandb_offline_logs_every_row_into_the_run_directory(tmp_path, subprocess_env):
    """``--wandb`` with ``WANDB_MODE=offline``: no network, a run file under RUN_DIR/wandb holding
    the same rows as metrics.csv (checked on the final evaluation's value and the metric names)."""
    env = {**subprocess_env, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    args = [*TINY_ARGS, "--total-timesteps", "256", "--output-dir", str(tmp_path), "--run-name", "wb", "--wandb"]
    out = cli(args, env)
    assert out.returncode == 0, out.stderr
    run = tmp_path / "wb"
    files = list((run / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(files) == 1, list((run / "wandb").iterdir())
    logged = files[0].read_bytes()
    m = read_metrics(run)
    assert repr(float(m["eval/return"][-1])).encode() in logged
    for k in m:
        if k.startswith(("train/", "eval/", "episode/")) and np.isfinite(m[k]).any():  # NaN: nothing to log
            assert k.encode() in logged, k
    assert (run / "wandb_id").read_text().strip() in files[0].name


def test_wandb_needs_a_run_directory():
    import ppo_jax

    with pytest.raises(ValueError, match="wandb=True logs beside the run directory"):
        ppo_jax.train(ppo_jax.TrainConfig(env="pointmass", output_dir=None, wandb=True, progress=False))


def test_the_command_modules_are_reachable_from_the_package(subprocess_env):
    """``import ppo_jax`` alone gives ``ppo_jax.evaluate``, ``.export``, ``.plot``, ``.video``,
    ``.sweep`` and ``.compare`` (as README's API uses them), each imported on first use."""
    code = (
        "import sys, ppo_jax\n"
        "names = ('evaluate', 'export', 'plot', 'video', 'sweep', 'compare')\n"
        "assert not any(f'ppo_jax.{n}' in sys.modules for n in names)\n"
        "print(ppo_jax.evaluate.play_gymnasium.__name__, ppo_jax.export.load_policy.__name__, "
        "ppo_jax.plot.plot_groups.__name__, ppo_jax.video.render_frames.__name__, "
        "ppo_jax.sweep.plan.__name__, ppo_jax.compare.write_results.__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=subprocess_env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [
        "play_gymnasium",
        "load_policy",
        "plot_groups",
        "render_frames",
        "plan",
        "write_results",
    ]


def test_boolean_flags_take_the_forms_users_type(capsys):
    from ppo_jax.cli import BOOL_HELP, parse_command
    from ppo_jax.compare import CompareArgs
    from ppo_jax.plot import PlotArgs
    from ppo_jax.train import parse

    cfg = parse(["--env", "pointmass", "--no-progress", "--wandb", "--anneal-lr", "--no-normalize-advantages"])
    assert (cfg.progress, cfg.wandb, cfg.anneal_lr, cfg.normalize_advantages) == (False, True, True, False)
    cfg = parse(["--env", "pointmass", "--progress", "False", "--clip-value", "--normalize-observations", "true"])
    assert (cfg.progress, cfg.clip_value, cfg.normalize_observations) == (False, True, True)
    assert parse(["--env", "pointmass", "--anneal-lr", "--seed", "3"]).seed == 3  # a bare flag takes no value
    assert parse_command(CompareArgs, ["--quick"]).quick and not parse_command(CompareArgs, ["--no-quick"]).quick
    assert parse_command(PlotArgs, ["run"]).run_dirs == ("run",)
    with pytest.raises(SystemExit):
        parse(["--help"])
    assert BOOL_HELP in " ".join(capsys.readouterr().out.split())
