"""Run directories: making one, refusing one that is taken or cannot be written, and
the checks a resume must pass before anything compiles."""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax

from ppo_jax.config import STATIC_FIELDS, TRACED_FIELDS, TrainConfig
from ppo_jax.host import distributed
from ppo_jax.host.checkpoint import committed_steps

#: The file :func:`writable` writes and removes (one a kill left behind holds no run).
PROBE = ".ppo_jax_write_test_"


def writable(directory: Path, what: str) -> Path:
    """``directory``, created if missing; raises ``ValueError`` if it cannot be written."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f"{PROBE}{jax.process_index()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ValueError(
            f"cannot write the {what} {directory} ({err.strerror or err}); choose a writable --output-dir "
            "(nothing was compiled or changed)"
        ) from err
    return directory


def task_label(env: str) -> str:
    """The short name of task ``env`` in a directory name: the task's name, or for a user's task
    given by its path (``dir/file.py:Class``, ``package.module:Class``) its class name."""
    return env.rpartition(":")[2] if ":" in env else env


def check_dir_name(name: str, what: str) -> str:
    """``name`` if it names one directory inside its parent; raises ``ValueError`` for a path
    (``a/b``, ``/abs``, ``..``) that would put the run outside ``--output-dir``."""
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise ValueError(
            f"{what} {name!r} is not one directory name (it would put the run outside --output-dir); "
            "choose a name without '/', e.g. --run-name my_run, and put the path in --output-dir"
        )
    return name


def new_run_dir(cfg: TrainConfig) -> Path:
    if cfg.run_name is not None:
        check_dir_name(cfg.run_name, "--run-name")
    # Process 0's clock names the run for every process.
    default = f"{task_label(cfg.env)}_s{cfg.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
    name = cfg.run_name or distributed.broadcast_str(default)
    run_dir = Path(cfg.output_dir) / name
    held = run_dir.is_dir() and any(not p.name.startswith(PROBE) for p in run_dir.iterdir())
    distributed.barrier("ppo_jax: run directory checked")  # by every process before any writes to it
    if held:
        raise FileExistsError(
            f"run directory {run_dir} already holds a run; pass --resume {run_dir} to continue it, "
            f"or choose another --run-name"
        )
    return writable(run_dir, "run directory")


def _changes(saved: TrainConfig, cfg: TrainConfig, fields: tuple[str, ...], sep: str) -> list[str]:
    """``"name{sep}old -> new"`` for each of ``fields`` whose value differs."""
    return [
        f"{k}{sep}{getattr(saved, k)!r} -> {getattr(cfg, k)!r}" for k in fields if getattr(saved, k) != getattr(cfg, k)
    ]


def traced_changes(saved: TrainConfig, cfg: TrainConfig) -> list[str]:
    """The traced settings a resume changes (they take effect; nothing recompiles for them)."""
    return _changes(saved, cfg, TRACED_FIELDS, " ")


def check_resumable(saved: TrainConfig, cfg: TrainConfig) -> None:
    """Refuses a resume that changes the shapes of the compiled program."""
    changed = _changes(saved, cfg, STATIC_FIELDS, ": ")
    if changed:
        raise ValueError(
            "cannot resume with settings that change the compiled program (" + "; ".join(changed) + "); "
            "drop those flags to continue the run as it was, or start a new run"
        )


def open_run_dir(cfg: TrainConfig) -> tuple[Path | None, TrainConfig | None]:
    """``(run directory or None, the resumed run's saved config or None)``; refuses a
    resume that cannot work."""
    if not cfg.resume:
        return (new_run_dir(cfg) if cfg.output_dir is not None else None), None
    resume_dir = Path(cfg.resume)
    if not (resume_dir / "config.json").exists():
        raise FileNotFoundError(
            f"--resume {resume_dir}: no run there (config.json is missing); pass a run directory made by ppo_jax.train"
        )
    saved = TrainConfig.load(resume_dir / "config.json")
    check_resumable(saved, cfg)
    writable(resume_dir, "resumed run directory")
    if not committed_steps(resume_dir / "checkpoints"):
        if not cfg.restart:
            raise FileNotFoundError(no_checkpoint_message(resume_dir))
        if distributed.is_primary():
            start_over(resume_dir)
        distributed.barrier("ppo_jax: restarted run directory cleared")
        return resume_dir, None
    return resume_dir, saved


def no_checkpoint_message(run_dir: Path) -> str:
    """Why ``--resume run_dir`` is refused when it has no checkpoint, and the ways on."""
    rows = _data_rows(run_dir / "metrics.csv")
    kept = f"its metrics.csv ({rows} rows) and config.json are kept as they are" if rows else "nothing was changed"
    return (
        f"--resume {run_dir}: no checkpoint to continue from (no complete step in {run_dir / 'checkpoints'}); "
        f"{kept}. Pass --restart with --resume to train it again from iteration 0 (the old files move to "
        f"{run_dir}/previous-<time>/), or start a new run"
    )


def _data_rows(path: Path) -> int:
    try:
        with path.open() as f:
            return max(0, sum(1 for _ in f) - 1)
    except OSError:
        return 0


#: The prefix of the folder a restarted run's earlier files are moved into.
PREVIOUS = "previous-"


def start_over(run_dir: Path) -> Path | None:
    """Moves every file of ``run_dir`` (a run restarted with ``--restart``) into
    ``run_dir/previous-<time>/``, earlier such folders excepted; returns that folder, or
    ``None`` if there was nothing to move. Each move is a rename, so nothing is copied
    and a crash in between leaves every file whole in one of the two places."""
    items = [p for p in run_dir.iterdir() if not p.name.startswith((PREVIOUS, PROBE))]
    if not items:
        return None
    aside = run_dir / f"{PREVIOUS}{time.strftime('%Y%m%d-%H%M%S')}"
    n = 1
    while aside.exists():
        n += 1
        aside = run_dir / f"{PREVIOUS}{time.strftime('%Y%m%d-%H%M%S')}-{n}"
    aside.mkdir()
    for p in items:
        p.rename(aside / p.name)
    return aside


def device_change(saved: Mapping[str, Any], now: int) -> str | None:
    """What resuming on another device count changes (``None`` if the count is the same,
    or the checkpoint does not record it)."""
    before = saved.get("num_devices")
    if before is None or before == now:
        return None
    how = f"pass --num-devices {before}" if jax.process_count() == 1 else f"run it on {before} devices in all"
    return (
        f"the checkpoint was saved from {before} device(s) and the run goes on with {now}: each device "
        "draws its own actions and minibatches, so from here the random streams differ from those of "
        f"an uninterrupted run (the algorithm does not); {how} to continue it bit for bit"
    )
