"""A run directory is data: reading one never runs code by itself.

A run whose config.json names a task of one's own by its path (``dir/file.py:Class``) would,
if its task were imported on reading, run that file's code on ``evaluate``, ``export``,
``plot``, ``train --resume``, ``sweep --resume`` and ``ppo_jax.load``. Each test here copies
one trained run, points its config.json at a task file written into the test's own directory
(a PointMass that writes a marker file when its module runs), and checks that the command
stops with exit 2 and a message naming ``--trust-task`` and the path, the marker unwritten;
and that with ``--trust-task`` (or ``--env`` the same path) the task is imported.

Trust lives in the process, by the file's absolute path, so every test writes its own file.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from conftest import TINY_CONFIG

import envs
import ppo_jax
from ppo_jax import TrainConfig

#: A task file whose module, when it runs, leaves ``imported`` next to itself.
MARKED_TASK = """\
from pathlib import Path

from envs.pointmass import PointMass

Path(__file__).with_name("imported").write_text("the task file ran")


class Marked(PointMass):
    pass
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One tiny run of a PointMass named by its path (one chunk; the shapes of TINY_CONFIG, so
    that the compiled programs come from the cache)."""
    where = tmp_path_factory.mktemp("trained")
    (where / "own_task.py").write_text(MARKED_TASK)
    cfg = TrainConfig(
        **(TINY_CONFIG | {"total_timesteps": 128, "num_eval_envs": 4}),
        env=f"{where / 'own_task.py'}:Marked",
        output_dir=str(where),
        run_name="run",
    )
    return ppo_jax.train(cfg).run_dir


def shared_run(trained: Path, where: Path) -> tuple[Path, str, Path]:
    """A copy of ``trained`` in ``where`` whose config.json names ``where/task.py:Marked``, as a
    run handed over from elsewhere would: ``(run directory, its task's path, the marker)``."""
    run = where / "run"
    shutil.copytree(trained, run)
    (where / "task.py").write_text(MARKED_TASK)
    path = f"{where / 'task.py'}:Marked"
    saved = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(saved | {"env": path}, indent=2))
    return run, path, where / "imported"


def refused(code: int, err: str, path: str, marker: Path) -> None:
    """Exit 2, the message naming the task file and both ways to trust it, and nothing imported."""
    assert code == 2, err
    assert not marker.exists(), "the task file ran"
    assert "Traceback" not in err and err.startswith("error: "), err
    file = path.rpartition(":")[0]
    assert f"the run names the task file {file}" in err and "importing it runs its code" in err, err
    assert f"--env {path} (the same path) or --trust-task" in err, err


def test_reading_a_run_imports_nothing_and_load_needs_trust(trained, tmp_path):
    run, path, marker = shared_run(trained, tmp_path)
    assert TrainConfig.load(run / "config.json").env == path  # read, checked for its form only
    assert not envs.is_trusted(path)
    with pytest.raises(envs.UntrustedTask, match=re.escape(f"--env {path} (the same path) or --trust-task")):
        ppo_jax.load(run)
    with pytest.raises(envs.UntrustedTask):
        envs.make(path)  # a path read from a file stays untrusted for every caller in the process
    assert not marker.exists()
    result = ppo_jax.load(run, trust_task=True)
    assert marker.exists() and result.config.env == path and envs.is_trusted(path)
    assert type(envs.make(path)).__name__ == "Marked"


def test_a_path_named_in_code_is_trusted(tmp_path):
    """A path named in code (``TrainConfig(env=...)``, ``envs.make(path)``) is imported by the
    checks of its class (``check_task``) and by ``envs.make``."""
    (tmp_path / "task.py").write_text(MARKED_TASK)
    path = f"{tmp_path / 'task.py'}:Marked"
    assert envs.canonical(path) == path and not (tmp_path / "imported").exists()  # the name alone imports nothing
    ppo_jax.config.check_task(TrainConfig(env=path, env_kwargs={"dt": 0.05}))  # its options checked
    assert (tmp_path / "imported").exists()
    with pytest.raises(ValueError, match="env_kwargs .*task .* has no option speed"):
        ppo_jax.config.check_task(TrainConfig(env=path, env_kwargs={"speed": 1.0}))


def test_evaluate(trained, tmp_path, capsys):
    from ppo_jax.evaluate import main

    run, path, marker = shared_run(trained, tmp_path)
    args = [str(run), "--backend", "mjx", "--episodes", "2"]
    refused(main(args), capsys.readouterr().err, path, marker)
    assert main([*args, "--trust-task"]) == 0
    assert marker.exists() and "(mjx), 2 episodes" in capsys.readouterr().out


def test_evaluate_in_gymnasium_refuses_a_task_of_ones_own_before_importing_it(trained, tmp_path, capsys):
    """Gymnasium has no twin of a task of one's own: the default backend says so and names the
    backends that score it, without importing the file, with or without --trust-task."""
    from ppo_jax.evaluate import main

    run, path, marker = shared_run(trained, tmp_path)
    for trust in ([], ["--trust-task"]):
        assert main([str(run), "--episodes", "2", *trust]) == 2
        err = capsys.readouterr().err
        assert "no Gymnasium counterpart" in err and "--backend mjx or --backend native" in err, err
        assert ("--trust-task" in err) == (not trust), err  # the hint where the file would not be imported
        assert not marker.exists(), "the task file ran"


def test_export(trained, tmp_path, capsys):
    from ppo_jax.export import main

    run, path, marker = shared_run(trained, tmp_path)
    args = [str(run), "--output", str(tmp_path / "policy.jax"), "--platforms", "cpu"]
    refused(main(args), capsys.readouterr().err, path, marker)
    assert not (tmp_path / "policy.jax").exists()
    assert main([*args, "--trust-task"]) == 0, capsys.readouterr().err
    assert marker.exists() and (tmp_path / "policy.jax").is_file()


def test_plot_needs_no_task(trained, tmp_path, capsys):
    from ppo_jax.plot import main

    run, _, marker = shared_run(trained, tmp_path)
    assert main([str(run), "--output", str(tmp_path / "curves.png")]) == 0, capsys.readouterr().err
    assert (tmp_path / "curves.png").is_file() and not marker.exists()


def test_video_refuses_a_task_of_ones_own_without_importing_it(trained, tmp_path, capsys):
    """A task named by its path never has a Gymnasium twin to render in: said from its name."""
    from ppo_jax import video
    from ppo_jax.evaluate import main

    run, _, marker = shared_run(trained, tmp_path)
    for trust in ([], ["--trust-task"]):
        assert main([str(run), "--backend", "mjx", "--video", str(tmp_path / "v.mp4"), *trust]) == 2
        assert "Traceback" not in capsys.readouterr().err
    with pytest.raises(ValueError, match="a task of one's own .* no Gymnasium counterpart to play in"):
        video.render(run, tmp_path / "v.mp4")
    assert not marker.exists() and not (tmp_path / "v.mp4").exists()


@pytest.mark.parametrize("trust", ["--trust-task", "--env"])
def test_train_resume(trained, tmp_path, capsys, trust):
    from ppo_jax.train import main, parse

    run, path, marker = shared_run(trained, tmp_path)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    refused(main(["--resume", str(run), "--total-timesteps", "256"]), capsys.readouterr().err, path, marker)
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before, "the refused resume wrote"
    flags = ["--trust-task"] if trust == "--trust-task" else ["--env", path]
    if trust == "--env":
        assert parse(["--resume", str(run), *flags]).env == path
        assert marker.exists()
        return
    assert main(["--resume", str(run), "--total-timesteps", "256", *flags]) == 0, capsys.readouterr().err
    saved = json.loads((run / "config.json").read_text())
    assert marker.exists() and saved["env"] == path and "trust_task" not in saved  # a flag, not a setting


@pytest.mark.parametrize("trust", ["--trust-task", "--env"])
def test_sweep_resume(trained, tmp_path, capsys, trust):
    from ppo_jax.sweep import main, parse

    run, path, marker = shared_run(trained, tmp_path)
    sweep_dir = tmp_path / "sweep"
    sweep_dir.mkdir()
    (sweep_dir / "sweep.json").write_text(json.dumps({"base": json.loads((run / "config.json").read_text())}))
    refused(main(["--resume", str(sweep_dir)]), capsys.readouterr().err, path, marker)
    flags = ["--trust-task"] if trust == "--trust-task" else ["--env", path]
    cfg, *_, resume = parse(["--resume", str(sweep_dir), *flags])
    assert marker.exists() and cfg.env == path and resume == str(sweep_dir)


def test_resume_refuses_another_path(trained, tmp_path, capsys):
    from ppo_jax.train import main

    run, path, marker = shared_run(trained, tmp_path)
    (tmp_path / "other.py").write_text(MARKED_TASK)
    assert main(["--resume", str(run), "--env", f"{tmp_path / 'other.py'}:Marked"]) == 2
    assert "differs from the resumed run's env" in capsys.readouterr().err and not marker.exists()


# --------------------------------------------------------------------------- bad input, said


@pytest.mark.parametrize("text", ["[]", "3", '"halfcheetah"'])
def test_a_config_that_is_not_an_object_is_named(trained, tmp_path, capsys, text):
    from ppo_jax.evaluate import main as evaluate
    from ppo_jax.plot import main as plot
    from ppo_jax.train import main as train

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    (run / "config.json").write_text(text)
    for command, args in (
        (evaluate, [str(run), "--backend", "mjx"]),
        (plot, [str(run), "--output", str(tmp_path / "c.png")]),
        (train, ["--resume", str(run)]),
    ):
        code, err = command(args), capsys.readouterr().err
        assert code == 2 and f"{run / 'config.json'}: a config is a JSON object" in err and "Traceback" not in err, err


def test_a_task_file_that_raises_on_import_is_said(tmp_path, capsys):
    from ppo_jax.train import main

    (tmp_path / "broken.py").write_text("raise RuntimeError('no such robot')\n")
    path = f"{tmp_path / 'broken.py'}:Robot"
    with pytest.raises(ValueError, match="raised RuntimeError while importing: no such robot"):
        envs.get_class(path)
    assert main(["--env", path, "--output-dir", str(tmp_path / "runs"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"task file {tmp_path / 'broken.py'} raised RuntimeError while importing: no such robot" in err
    assert "Traceback" not in err and not (tmp_path / "runs").exists()


@pytest.mark.parametrize("where", ["a directory", "no parent"])
def test_evaluate_json_is_checked_before_scoring(trained, tmp_path, capsys, where):
    from ppo_jax.evaluate import main

    target = tmp_path if where == "a directory" else tmp_path / "missing" / "score.json"
    assert main([str(trained), "--backend", "mjx", "--episodes", "2", "--json", str(target)]) == 2
    out, err = capsys.readouterr()
    assert out == "", "scored, then the report was lost"
    assert ("is a directory" if where == "a directory" else f"there is no directory {tmp_path / 'missing'}") in err


def test_evaluate_json_writes_the_report(trained, tmp_path, capsys):
    from ppo_jax.evaluate import main

    assert main([str(trained), "--backend", "mjx", "--episodes", "2", "--json", str(tmp_path / "s.json")]) == 0
    report = json.loads((tmp_path / "s.json").read_text())
    assert report["backend"] == "mjx" and len(report["returns"]) == 2
    assert f"return {report['mean_return']:.2f}" in capsys.readouterr().out
