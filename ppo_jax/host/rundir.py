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


def writable(directory: Path, what: str) -> Path:
    """``directory``, created if missing; raises ``ValueError`` if it cannot be written."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".ppo_jax_write_test_{jax.process_index()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ValueError(
            f"cannot write the {what} {directory} ({err.strerror or err}); choose a writable --output-dir "
            "(nothing was compiled or changed)"
        ) from err
    return directory


def new_run_dir(cfg: TrainConfig) -> Path:
    # Process 0's clock names the run for every process.
    name = cfg.run_name or distributed.broadcast_str(f"{cfg.env}_s{cfg.seed}_{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir = Path(cfg.output_dir) / name
    held = run_dir.is_dir() and any(run_dir.iterdir())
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
    return writable(resume_dir, "resumed run directory"), saved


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
