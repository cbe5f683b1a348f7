"""A run directory is data: its bookkeeping files are written atomically, a resume never
loses what was written (metrics.csv is appended to; a resume without a checkpoint is
refused unless ``--restart``, which keeps the old files aside), a damaged metrics.csv is
read with a message naming the file and line, and every run lands under ``--output-dir``
with a name from the task's short name."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import small

import ppo_jax
from ppo_jax.host import files, rundir
from ppo_jax.host.logs import MetricsError, read_metrics, read_rows
from ppo_jax.host.sweep import train_sweep
from ppo_jax.train import main as train_main


def snapshot(directory: Path) -> dict[str, bytes]:
    """Every file under ``directory`` (relative path -> bytes)."""
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------- atomic writes


def test_a_failed_write_leaves_the_previous_file_whole_and_no_temporary_behind(tmp_path, monkeypatch):
    path = tmp_path / "config.json"
    files.write_atomic(path, "old")
    monkeypatch.setattr(files.os, "replace", lambda *a: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    with pytest.raises(OSError, match="No space left"):
        files.write_atomic(path, "new" * 1000)
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]


WRITER = """
import importlib.util, sys
spec = importlib.util.spec_from_file_location("files", sys.argv[2])  # the module alone: no JAX to import
files = importlib.util.module_from_spec(spec)
spec.loader.exec_module(files)
write_atomic = files.write_atomic
n = 8 << 20
print("writing", flush=True)
i = 0
while True:
    write_atomic(sys.argv[1], (b"A" if i % 2 else b"B") * n)
    i += 1
"""


def test_a_process_killed_while_writing_leaves_one_whole_version(tmp_path):
    """SIGKILL at seeded random moments of a loop of 8 MB atomic writes: the file is always
    one whole version (all A or all B, 8 MB), never a mix or a cut one. A plain
    ``Path.write_bytes`` in the same loop leaves cut files (the control)."""
    path = tmp_path / "f.bin"
    rng = np.random.default_rng(0)
    for plain in (False, True):
        cut = 0
        for _ in range(4 if plain else 6):
            code = WRITER.replace("write_atomic(sys.argv[1], ", "open(sys.argv[1], 'wb').write(") if plain else WRITER
            argv = [sys.executable, "-c", code, str(path), files.__file__]
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
            assert proc.stdout.readline().strip() == "writing"
            time.sleep(0.3 + rng.uniform(0.0, 0.4))
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            data = path.read_bytes() if path.exists() else b""
            whole = len(data) == 8 << 20 and data.count(data[:1]) == len(data)
            cut += not whole
            if not plain:
                assert whole, f"{len(data)} bytes after a kill"
        if plain:
            assert cut > 0, "the plain write was never caught mid-write: the control shows nothing"


def test_config_json_of_a_resumed_run_survives_a_failed_rewrite(tmp_path, monkeypatch):
    ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", total_timesteps=1))
    before = (tmp_path / "r" / "config.json").read_bytes()

    def fail(path, data):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr("ppo_jax.host.loop.write_atomic", fail)
    with pytest.raises(OSError):
        ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", total_timesteps=1, resume=str(tmp_path / "r")))
    assert (tmp_path / "r" / "config.json").read_bytes() == before


# --------------------------------------------------------------------------- resume never loses


def test_resume_without_a_checkpoint_is_refused_and_restart_keeps_the_old_files(tmp_path, capsys):
    run = tmp_path / "r"
    ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", total_timesteps=1))
    for p in sorted((run / "checkpoints").rglob("*"), reverse=True):
        p.unlink() if p.is_file() else p.rmdir()
    before = snapshot(run)
    args = ["--resume", str(run), "--no-progress"]
    assert train_main(args) == 2
    err = capsys.readouterr().err
    assert "no checkpoint to continue from" in err and "--restart" in err and "metrics.csv (4 rows)" in err
    assert snapshot(run) == before  # nothing truncated, rewritten or created

    assert train_main([*args, "--restart"]) == 0
    (aside,) = [p for p in run.iterdir() if p.name.startswith(rundir.PREVIOUS)]
    assert snapshot(aside) == {k: v for k, v in before.items()}  # every old file, byte for byte
    assert read_metrics(run)["iteration"].tolist() == [0, 1, 2, 3]  # trained again from iteration 0
    assert json.loads((run / "config.json").read_text())["restart"] is False  # a one-off, not a setting


def test_metrics_csv_is_appended_to_and_rows_past_the_checkpoint_are_dropped(tmp_path):
    run = tmp_path / "r"
    steps = small().steps_per_chunk
    ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", total_timesteps=steps))
    text = (run / "metrics.csv").read_text()
    # What a process killed after its checkpoint at 3 leaves: two more rows, the second cut off.
    header = text.splitlines()[0].split(",")
    row = lambda it: ",".join(str(it) if c == "iteration" else "1.5" for c in header)  # noqa: E731
    with (run / "metrics.csv").open("a") as f:
        f.write(row(4) + "\n" + row(5)[:9])
    ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", total_timesteps=2 * steps, resume=str(run)))
    after = (run / "metrics.csv").read_text()
    assert after.startswith(text)  # the rows up to the checkpoint, byte for byte
    np.testing.assert_array_equal(read_metrics(run)["iteration"], np.arange(7))
    assert read_metrics(run)["train/policy_loss"][4] != 1.5  # the row of the lost iteration 4 is the new one


def test_a_resume_that_fails_while_dropping_rows_leaves_metrics_csv_whole(tmp_path, monkeypatch):
    """The rows past the checkpoint are dropped by writing a new file and renaming it: a
    failure while the kept rows are written (here: the CSV writer raising) leaves the old
    file as it was. Truncating the file and writing it again would have lost every row."""
    run = tmp_path / "r"
    ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", total_timesteps=1))
    with (run / "metrics.csv").open("a") as f:
        f.write("4,")  # a cut row: the resume must rewrite the file
    before = (run / "metrics.csv").read_bytes()

    def fail(self, rows):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("csv.DictWriter.writerows", fail)
    with pytest.raises(OSError, match="No space left"), pytest.warns(UserWarning, match="cut short"):
        ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", total_timesteps=10**6, resume=str(run)))
    assert (run / "metrics.csv").read_bytes() == before


def test_a_sweep_resumed_without_checkpoints_is_refused_and_restart_starts_it_again(tmp_path):
    base = small(output_dir=str(tmp_path), total_timesteps=1)
    first = train_sweep(base, 2, name="sw", log=lambda _: None)
    home = first.sweep_dir
    for r in first.runs:
        for p in sorted((r.run_dir / "checkpoints").rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
    before = snapshot(home)
    with pytest.raises(FileNotFoundError, match=r"no checkpoint to continue from.*2 of the sweep's 2 runs"):
        train_sweep(base, resume=home, log=lambda _: None)
    assert snapshot(home) == before
    again = train_sweep(base, resume=home, restart=True, log=lambda _: None)
    assert [int(r.state.iteration) for r in again.runs] == [3, 3]
    for r in first.runs:
        (aside,) = [p for p in r.run_dir.iterdir() if p.name.startswith(rundir.PREVIOUS)]
        assert (aside / "metrics.csv").read_bytes() == before[f"{r.run_dir.name}/metrics.csv"]


# --------------------------------------------------------------------------- damaged metrics.csv


def write_csv(path: Path, lines: list[str], end: str = "\n") -> Path:
    path.write_text("\n".join(lines) + end)
    return path


HEADER = "iteration,env_steps,wall_s,eval/return"


def test_a_cut_last_row_is_skipped_with_a_warning_naming_the_file_and_line(tmp_path):
    path = write_csv(tmp_path / "metrics.csv", [HEADER, "0,0,0.0,-1.5", "1,64,0.5,", "2,128,1.0,-0"], end="")
    with pytest.warns(UserWarning, match=rf"{path} line 4 is cut short"):
        header, rows = read_rows(path)
    assert [r["iteration"] for r in rows] == ["0", "1"]
    write_csv(path, [HEADER, "0,0,0.0,-1.5", "1,64"])  # a row with too few fields at the end
    with pytest.warns(UserWarning, match="line 3 is cut short"):
        metrics = read_metrics(tmp_path)
    np.testing.assert_array_equal(metrics["eval/return"], [-1.5])


@pytest.mark.parametrize(
    "lines, line, what",
    [
        ([HEADER, "0,0,0.0,-1.5", "1,6x4,0.5,", "2,128,1.0,3"], 3, "env_steps='6x4' is not a number"),
        ([HEADER, "0,0,0.0", "1,64,0.5,2"], 2, "3 fields where the header has 4"),
        ([HEADER, ",0,0.0,1"], 2, "iteration is empty"),
        (["garbage"], 1, "not a metrics header"),
    ],
)
def test_any_other_bad_row_is_an_error_naming_the_file_and_line(tmp_path, lines, line, what):
    path = write_csv(tmp_path / "metrics.csv", lines)
    with pytest.raises(MetricsError, match=rf"{path} line {line}.*{what}" if line > 1 else what):
        read_rows(path)


# --------------------------------------------------------------------------- run names


def test_a_user_task_run_is_named_by_its_class_and_lands_under_the_output_dir(tmp_path, monkeypatch):
    assert rundir.task_label("/abs/dir/my_task.py:Puck") == "Puck"
    assert rundir.task_label("pkg.tasks:Walker") == "Walker"
    assert rundir.task_label("hopper") == "hopper"
    out = tmp_path / "out"
    cfg = small(output_dir=str(out))
    made = rundir.new_run_dir(cfg.replace(env="pointmass"))
    assert made.parent == out and made.name.startswith("pointmass_s0_")
    for bad in ("../elsewhere", "/tmp/abs", "a/b", ".."):
        with pytest.raises(ValueError, match="not one directory name"):
            rundir.new_run_dir(cfg.replace(run_name=bad))
    assert sorted(p.name for p in out.iterdir()) == [made.name]


def test_a_new_sweep_refuses_a_directory_that_holds_runs(tmp_path):
    ppo_jax.train(small(output_dir=str(tmp_path / "sw"), run_name="r", total_timesteps=1))
    with pytest.raises(FileExistsError, match=r"already holds runs \(r\)"):
        train_sweep(small(output_dir=str(tmp_path), total_timesteps=1), 2, name="sw", log=lambda _: None)
    with pytest.raises(ValueError, match="not one directory name"):
        train_sweep(small(output_dir=str(tmp_path), total_timesteps=1), 2, name="../up", log=lambda _: None)
