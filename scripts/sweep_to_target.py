"""Env steps to a target return, per setting of a sweep: how a layout is judged.

    python scripts/sweep_to_target.py SWEEP_DIR [SWEEP_DIR ...] [--target R] [--json PATH]

For every setting of each sweep (``python -m ppo_jax.sweep``: the runs that differ only
by seed), reads each run's ``metrics.csv`` evaluations (the deterministic policy on the
training task, ``eval/return``) and reports: the seeds whose evaluation reached the
target, the env steps at which each first did (mean +- std over those seeds), and the
last and best evaluation (mean +- std over all seeds). ``--target`` defaults to the
task's first published score (``ppo_jax.presets.PUBLISHED``). The sweep's own wall time
is shared by its K vmapped runs, so wall time to a score is measured on one run
(``scripts/time_to_result.py``), at the env steps this script finds.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ppo_jax.config import TrainConfig
from ppo_jax.host.logs import evals_from_metrics, read_metrics
from ppo_jax.host.sweep import read_spec
from ppo_jax.presets import PUBLISHED


def evaluations(run_dir: Path) -> list[tuple[int, float]]:
    """``(env steps, eval/return)`` of each evaluation row of a run."""
    evals = evals_from_metrics(read_metrics(run_dir))
    return [(int(s), float(r)) for s, r in zip(evals["env_steps"], evals["return"], strict=True)]


def summarise(sweep_dir: Path, target: float | None) -> list[dict[str, Any]]:
    spec = read_spec(sweep_dir)
    swept = sorted(spec["values"])
    groups: dict[str, list[tuple[TrainConfig, list[tuple[int, float]]]]] = defaultdict(list)
    for name in spec["runs"]:
        run = sweep_dir / name
        if not (run / "metrics.csv").exists():
            continue  # a run that has not logged yet (a sweep still starting)
        config = TrainConfig.load(run / "config.json")
        setting = ", ".join(f"{n}={getattr(config, n)}" for n in swept) or "(one setting)"
        groups[setting].append((config, evaluations(run)))
    rows = []
    for setting, runs in groups.items():
        config = runs[0][0]
        goal = PUBLISHED[config.env][0][0] if target is None else target
        hits = [next((s for s, r in evs if r >= goal), None) for _, evs in runs]
        reached = [h for h in hits if h is not None]
        last = [evs[-1][1] for _, evs in runs]
        best = [max(r for _, r in evs) for _, evs in runs]
        rows.append(
            {
                "sweep": sweep_dir.name,
                "setting": setting,
                "target": goal,
                "seeds": len(runs),
                "reached": len(reached),
                "steps_to_target": reached,
                "last_env_steps": int(np.mean([evs[-1][0] for _, evs in runs])),
                "last": (float(np.mean(last)), float(np.std(last))),
                "best": (float(np.mean(best)), float(np.std(best))),
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("sweeps", nargs="+", type=Path)
    parser.add_argument("--target", type=float, default=None)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = [row for d in args.sweeps for row in summarise(d, args.target)]
    print("| sweep | setting | seeds reaching the target | env steps to it | last evaluation | best |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        steps = r["steps_to_target"]
        to = f"{np.mean(steps) / 1e6:.2f}M +- {np.std(steps) / 1e6:.2f}M" if steps else "-"
        print(
            f"| {r['sweep']} | {r['setting']} | {r['reached']}/{r['seeds']} (target {r['target']:g}) | {to} "
            f"| {r['last'][0]:.1f} +- {r['last'][1]:.1f} at {r['last_env_steps'] / 1e6:.2f}M "
            f"| {r['best'][0]:.1f} +- {r['best'][1]:.1f} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
