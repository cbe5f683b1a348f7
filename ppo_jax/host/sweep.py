"""Sweeps: K = seeds x (grid of traced values) runs of one config as **one** compiled
program, the chunk of :mod:`ppo_jax.core.trainer` under ``jax.vmap`` over the runs
(``python -m ppo_jax.sweep``; what it writes: :mod:`ppo_jax.sweep`).

Sizes are static and shared; what differs between runs (the seed, and the traced
settings of :data:`ppo_jax.config.TRACED_FIELDS`) is data in the stacked train
state, so nothing recompiles per run. The program is :func:`ppo_jax.core.program.build`'s
for K runs, driven by :func:`ppo_jax.host.loop.drive`; a run whose losses or parameters
become non-finite is marked diverged there and the others go on.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ppo_jax.config import TRACED_FIELDS, TrainConfig
from ppo_jax.core import program
from ppo_jax.core.trainer import resolve_backend
from ppo_jax.host import distributed, loop
from ppo_jax.host.checkpoint import committed_steps
from ppo_jax.host.files import write_atomic
from ppo_jax.host.result import TrainResult
from ppo_jax.host.rundir import (
    check_dir_name,
    no_checkpoint_message,
    start_over,
    task_label,
    writable,
)

SWEEP_FILE = "sweep.json"


@dataclasses.dataclass
class RunSummary:
    """One run of a sweep: its settings, its evaluations and how it ended."""

    name: str
    seed: int
    values: dict[str, Any]  # the swept settings' values
    run_dir: Path | None
    final_return: float  # the last evaluation's mean return (NaN if none)
    best_return: float
    env_steps: int
    diverged: str | None  # the reason, if it diverged


@dataclasses.dataclass
class SweepResult:
    """What a sweep produced: one :class:`~ppo_jax.host.result.TrainResult` per run (a
    diverged run's is its last finite state), their summaries, the sweep's wall time."""

    configs: list[TrainConfig]
    runs: list[TrainResult]
    summaries: list[RunSummary]
    sweep_dir: Path | None
    wall_s: float

    def table(self) -> str:
        return summary_markdown(self.summaries, self.configs[0], self.wall_s)


def plan(
    base: TrainConfig, seeds: Sequence[int], values: Mapping[str, Sequence[Any]] | None = None
) -> list[TrainConfig]:
    """The configs of a sweep: every seed for every combination of ``values``
    (``{traced field: [v1, v2, ...]}``), in that order; each is validated."""
    values = dict(values or {})
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("a sweep needs at least one seed (--seeds N)")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds {seeds} repeat a seed; give each once")
    for name, vals in values.items():
        if name not in TRACED_FIELDS:
            if name in {f.name for f in dataclasses.fields(TrainConfig)}:
                raise ValueError(
                    f"{name} shapes the compiled program (or is not a number it reads), so runs with different "
                    f"values cannot share one; sweep only traced settings ({', '.join(TRACED_FIELDS)}), "
                    f"or run one sweep per {name}"
                )
            raise ValueError(f"{name} is not a setting; traced settings: {', '.join(TRACED_FIELDS)}")
        if not vals:
            raise ValueError(f"{name}: no values given")
        if len(set(vals)) != len(vals):
            raise ValueError(f"{name} values {list(vals)} repeat a value")
    names = list(values)
    configs = []
    for combo in itertools.product(*(values[n] for n in names)):
        for seed in seeds:
            configs.append(base.replace(seed=seed, resume=None, run_name=None, **dict(zip(names, combo, strict=True))))
    return configs


def run_name(cfg: TrainConfig, swept: Sequence[str]) -> str:
    """``{task}_{algo}_s{seed}`` (the task's short name, :func:`~ppo_jax.host.rundir.task_label`)
    and each swept setting's ``name=value``."""
    parts = [f"{task_label(cfg.env)}_{cfg.algo}_s{cfg.seed}"] + [f"{n}={getattr(cfg, n)!r}" for n in swept]
    return "_".join(parts)


# --------------------------------------------------------------------------- the driver


def train_sweep(
    cfg: TrainConfig,
    seeds: int | Sequence[int] = 3,
    values: Mapping[str, Sequence[Any]] | None = None,
    *,
    name: str | None = None,
    resume: str | Path | None = None,
    restart: bool = False,
    progress_fn: Callable[[int, int], None] | None = None,
    log: Callable[[str], None] = print,
) -> SweepResult:
    """Trains every run of :func:`plan` (``seeds``: a count from ``cfg.seed``, or the
    seeds) as one compiled program, to ``cfg.total_timesteps`` env steps each.

    Writes under ``cfg.output_dir/name`` (nothing if ``cfg.output_dir`` is ``None``):
    ``sweep.json`` and a run directory per run (:func:`ppo_jax.sweep.sweep` adds the summary).
    ``resume``: a sweep directory to continue (its ``sweep.json`` gives the runs;
    ``cfg.total_timesteps`` may be raised); a resume is refused where a run that did not
    diverge has no checkpoint, unless ``restart`` (every run starts again from iteration 0,
    its old files moved to ``previous-<time>/`` in its directory). ``progress_fn(env_steps, total)`` is
    called after every chunk with each run's env steps so far.
    """
    if distributed.launch_settings(cfg) and cfg.num_processes != 1:
        raise ValueError(
            "a sweep runs in one process (its runs share one program there); drop --coordinator-address, "
            "--num-processes and --process-id, or train one run on several processes with ppo_jax.train"
        )
    base, seeds, values, sweep_dir = _sweep_of(cfg, seeds, values, name, resume, log)
    configs = plan(base, seeds, values)
    swept = list(values or {})
    names = [run_name(c, swept) for c in configs]
    if sweep_dir is not None:
        configs = [c.replace(output_dir=str(sweep_dir), run_name=n) for c, n in zip(configs, names, strict=True)]
        if resume is None:
            spec = {"base": json.loads(base.to_json()), "seeds": seeds, "values": values or {}, "runs": names}
            write_atomic(sweep_dir / SWEEP_FILE, json.dumps(spec, indent=2))
    runs = [loop.Run(c, sweep_dir / n if sweep_dir is not None else None) for c, n in zip(configs, names, strict=True)]
    resuming = resume is not None
    if resuming:
        resuming = _check_resumable(runs, restart)

    def after_chunk(iteration: int, metrics: Any, evaluation: Any) -> None:
        if progress_fn is not None:
            progress_fn(iteration * base.batch_size, base.num_iterations * base.batch_size)

    log(f"sweep of {len(configs)} runs ({', '.join(swept) or 'seeds'}) in {sweep_dir or 'memory'}")
    outcome = loop.drive(
        program.build(base, len(configs), configs),
        runs,
        home=sweep_dir,
        resuming=resuming,
        on_divergence="mark",
        after_chunk=after_chunk,
        log=log,
    )
    summaries = [
        _summary(n, c, swept, r, bad)
        for n, c, r, bad in zip(names, configs, outcome.results, outcome.diverged, strict=True)
    ]
    return SweepResult(configs, outcome.results, summaries, sweep_dir, outcome.wall_s)


def _sweep_of(
    cfg: TrainConfig, seeds: Any, values: Any, name: str | None, resume: str | Path | None, log: Any
) -> tuple[TrainConfig, list[int], Any, Path | None]:
    """``(base config, seeds, swept values, sweep directory)``: a resumed sweep's from its
    ``sweep.json`` (with ``cfg``'s budget), or a new one's."""
    if resume is not None:
        spec = read_spec(Path(resume))
        base = TrainConfig.from_json(json.dumps(spec["base"]))
        base = base.replace(total_timesteps=cfg.total_timesteps, progress=cfg.progress)
        return base, spec["seeds"], spec["values"], Path(resume)
    base = resolve_backend(cfg, log)
    seeds = list(range(cfg.seed, cfg.seed + seeds)) if isinstance(seeds, int) else list(seeds)
    return base, seeds, values, _new_sweep_dir(base, name) if base.output_dir is not None else None


def read_spec(sweep_dir: Path) -> dict[str, Any]:
    """A sweep directory's ``sweep.json`` (what was swept)."""
    if not (sweep_dir / SWEEP_FILE).exists():
        raise FileNotFoundError(f"--resume {sweep_dir}: no sweep there ({SWEEP_FILE} is missing)")
    return json.loads((sweep_dir / SWEEP_FILE).read_text())


def _check_resumable(runs: Sequence[loop.Run], restart: bool) -> bool:
    """Whether a resumed sweep continues (``True``) or starts again (``False``, only with
    ``restart``: every run's old files moved aside, :func:`~ppo_jax.host.rundir.start_over`);
    refuses one in which a run that did not diverge has no checkpoint."""
    bare = [
        r.run_dir
        for r in runs
        if not committed_steps(r.run_dir / "checkpoints") and not (r.run_dir / loop.DIVERGED).exists()
    ]
    if not bare:
        return True
    if not restart:
        raise FileNotFoundError(
            no_checkpoint_message(bare[0]) + f" ({len(bare)} of the sweep's {len(runs)} runs have none)"
        )
    for r in runs:
        if r.run_dir.is_dir():
            start_over(r.run_dir)
    return False


def _new_sweep_dir(base: TrainConfig, name: str | None) -> Path:
    if name is not None:
        check_dir_name(name, "--name")
    name = name or f"sweep_{task_label(base.env)}_{base.algo}_{time.strftime('%Y%m%d-%H%M%S')}"
    path = Path(base.output_dir) / name
    if (path / SWEEP_FILE).exists():
        raise FileExistsError(f"sweep directory {path} already holds a sweep; pass --resume {path} to continue it")
    held = sorted(p.parent.name for p in path.glob("*/config.json")) if path.is_dir() else []
    if held:
        raise FileExistsError(
            f"directory {path} already holds runs ({', '.join(held[:3])}{', ...' if len(held) > 3 else ''}); "
            "a new sweep needs a directory of its own: choose another --name or --output-dir"
        )
    return writable(path, "sweep directory")


def _summary(name: str, cfg: TrainConfig, swept: Sequence[str], res: TrainResult, diverged: str | None) -> RunSummary:
    returns = res.evals["return"]
    steps = int(res.metrics["env_steps"][-1]) if len(res.metrics.get("env_steps", [])) else 0
    return RunSummary(
        name,
        cfg.seed,
        {n: getattr(cfg, n) for n in swept},
        res.run_dir,
        float(returns[-1]) if len(returns) else math.nan,
        float(np.max(returns)) if len(returns) else math.nan,
        steps,
        diverged,
    )


# --------------------------------------------------------------------------- summary


def _mean_std(xs: Sequence[float]) -> str:
    xs = [x for x in xs if math.isfinite(x)]
    if not xs:
        return "n/a"
    return f"{np.mean(xs):.1f} +- {np.std(xs):.1f}" if len(xs) > 1 else f"{xs[0]:.1f}"


def summary_markdown(summaries: Sequence[RunSummary], base: TrainConfig, wall_s: float) -> str:
    """The per-run table and, with several seeds, the per-setting one (mean +- std over seeds)."""
    swept = list(summaries[0].values)
    head = ["run", "seed", *swept, "env steps", "final eval return", "best eval return", "status"]
    lines = [
        f"# Sweep: {base.env} ({base.algo}, {base.backend}), {len(summaries)} runs in {wall_s:.0f} s",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for s in summaries:
        cells = [s.name, str(s.seed), *(repr(s.values[n]) for n in swept), f"{s.env_steps:,}"]
        cells += [f"{s.final_return:.1f}", f"{s.best_return:.1f}", f"diverged: {s.diverged}" if s.diverged else "ok"]
        lines.append("| " + " | ".join(cells) + " |")
    groups: dict[tuple[Any, ...], list[RunSummary]] = {}
    for s in summaries:
        groups.setdefault(tuple(s.values[n] for n in swept), []).append(s)
    if any(len(g) > 1 for g in groups.values()):
        head = [*swept, "seeds", "final eval return (mean +- std)", "best eval return (mean +- std)", "diverged"]
        lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for key, group in groups.items():
            cells = [repr(v) for v in key] + [str(len(group))]
            ok = [g for g in group if not g.diverged]
            cells += [_mean_std([g.final_return for g in ok]), _mean_std([g.best_return for g in ok])]
            cells.append(str(len(group) - len(ok)))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
