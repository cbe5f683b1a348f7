"""The comparison experiment: ``python -m ppo_jax.compare [--settings sb3|tuned] [--tasks ...] [--algos ...] [--seeds 3]``.

Trains PPO, A2C and TRPO on the MuJoCo tasks over ``--seeds`` seeds, scores every
run in Gymnasium (``--episodes`` episodes of its deterministic policy, as
published tables are scored) and writes, under ``--output-dir``:

- ``results.md`` (and ``results.json``): per task and algorithm, the Gymnasium
  return (mean +- std over seeds, and each seed's), env steps, wall time, status,
  beside the published figures;
- ``<task>.png``: learning curves of the algorithms (mean +- std band over
  seeds) against env steps and against wall time;
- ``<task>_<algo>/``: a sweep directory (:mod:`ppo_jax.sweep`: the seeds of
  one algorithm on one task train as one compiled program) with one run
  directory per seed, each with its ``score.json``.

``--settings sb3`` uses the settings the published comparison was made with
(:data:`SB3_SETTINGS`: PPO lr 3e-4, 2048 steps per rollout, minibatch 64, 10
epochs, gamma 0.99; A2C lr 7e-4, 5 steps per rollout; TRPO lr 1e-3, 2048 steps,
minibatch 128; 1M env steps), a rollout of ``n`` steps becoming ``8`` envs x
``n / 8`` steps (A2C: 8 envs x 5 steps, one update per 40 env steps where SB3
makes one per 5 on one env). ``--settings tuned`` uses the presets
(``ppo_jax.presets.PRESETS``: ``python -m ppo_jax.train --env E --algo A``).

The experiment survives its own failures: a run that diverges is reported as
such and its seeds' siblings go on; a (task, algorithm) that fails outright
(e.g. out of memory) is reported with its error and the next one starts.
Started again with the same ``--output-dir``, it skips what has finished,
resumes a cut sweep from its checkpoints and retries what failed. A progress
line says which (task, algorithm) runs, how far it is and the time left.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from ppo_jax.cli import make_callable, parse_command
from ppo_jax.host.files import write_atomic
from ppo_jax.presets import PUBLISHED

#: The tasks of the published comparison (the default ``--tasks``); any task with a Gymnasium
#: twin (``envs.GYMNASIUM_IDS``: all eleven of Gymnasium's MuJoCo suite) can be given, by name or id.
TASKS = ("halfcheetah", "hopper", "reacher", "humanoid", "humanoidstandup")
ALGOS = ("ppo", "a2c", "trpo")


def experiment_config(task: str, algo: str, settings: str, **overrides: Any) -> ppo_jax.TrainConfig:
    """The config one (task, algorithm) of the experiment trains."""
    from ppo_jax.presets import SB3_SETTINGS, TASK_EXTRAS, preset

    if settings == "sb3":
        return preset(
            task, algo, **{**SB3_SETTINGS[algo], **(TASK_EXTRAS.get(task, {}) if algo == "ppo" else {}), **overrides}
        )
    if settings == "tuned":
        return preset(task, algo, **overrides)
    raise ValueError(f"settings={settings!r}: use 'sb3' or 'tuned'")


def quick(cfg: ppo_jax.TrainConfig) -> dict[str, Any]:
    """``--quick``: two iterations in one-iteration chunks, two evaluation episodes."""
    return dict(total_timesteps=2 * cfg.batch_size, iterations_per_chunk=1, eval_every=1, num_eval_envs=2)


@dataclasses.dataclass(frozen=True)
class CompareArgs:
    """The comparison experiment: PPO, A2C and TRPO on the MuJoCo tasks."""

    settings: Literal["sb3", "tuned"] = "sb3"
    """``sb3``: the settings of the published comparison; ``tuned``: the presets."""
    tasks: tuple[str, ...] = TASKS
    """Tasks by name or Gymnasium id: any of the eleven with a Gymnasium twin (default: the published comparison's five)."""
    algos: tuple[str, ...] = ALGOS
    seeds: int = 3
    """Seeds 0 .. N-1 of every (task, algorithm)."""
    total_timesteps: int | None = None
    """Env steps per run (default: the settings' own, 1M for ``sb3``)."""
    backend: Literal["native", "mjx"] = "native"
    """Physics while training (scoring is always in Gymnasium)."""
    episodes: int = 20
    """Gymnasium episodes per run's score."""
    output_dir: str | None = None
    """Where the experiment is written (default ``experiments/compare_<settings>``)."""
    quick: bool = False
    """A tiny budget (two iterations per run, two episodes) to check the pipeline, e.g. in CI."""


@dataclasses.dataclass
class Entry:
    """One (task, algorithm) of the experiment."""

    task: str
    algo: str
    status: str  # "finished", "failed: ...", or "n of m diverged"
    env_steps: int = 0
    wall_s: float = math.nan
    scores: list[float | None] = dataclasses.field(default_factory=list)  # per seed; None: diverged
    seeds: list[int] = dataclasses.field(default_factory=list)


def _score(run_dir: Path, episodes: int) -> float | None:
    """The run's Gymnasium score (``score.json``, written once)."""
    from ppo_jax.host.loop import DIVERGED
    from ppo_jax.tools.scoring import evaluate

    if (run_dir / DIVERGED).exists():
        return None
    path = run_dir / "score.json"
    if path.exists():
        saved = json.loads(path.read_text())
        if len(saved.get("returns", [])) == episodes:
            return float(saved["mean_return"])
    report = evaluate(run_dir, episodes=episodes)
    write_atomic(path, json.dumps(report.to_dict(), indent=2))
    return report.mean_return


def _finished(sweep_dir: Path) -> bool:
    return (sweep_dir / "summary.json").exists() and not (sweep_dir / "FAILED").exists()


def _entry_of(task: str, algo: str, sweep_dir: Path, episodes: int) -> Entry:
    from ppo_jax.tools import plot

    summary = json.loads((sweep_dir / "summary.json").read_text())
    scores, seeds, steps, wall = [], [], 0, math.nan
    for run in summary["runs"]:
        run_dir = sweep_dir / run["name"]
        seeds.append(run["seed"])
        scores.append(_score(run_dir, episodes))
        steps = max(steps, run["env_steps"])
        if not run["diverged"] and math.isnan(wall):
            wall = float(plot.load_curve(run_dir).wall_s[-1])
    bad = sum(s is None for s in scores)
    status = "finished" if not bad else f"{bad} of {len(scores)} diverged"
    return Entry(task, algo, status, steps, wall, scores, seeds)


def _fmt_time(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "n/a"
    m, s = divmod(int(round(seconds)), 60)
    return f"{m // 60}:{m % 60:02d}:{s:02d}" if m >= 60 else f"{m}:{s:02d}"


class _Progress:
    """``[i/n] task algo, K seeds: steps/total (pct), elapsed; about T left``."""

    def __init__(self, plan: Sequence[tuple[str, str, int]], log: Callable[[str], None]):
        self.plan = plan  # (task, algo, env steps per seed x seeds)
        self.log = log
        self.t0 = time.perf_counter()
        self.done_steps = 0  # env steps of finished items trained in this process
        self.done_time = 0.0
        self._last = 0.0

    def start(self, index: int) -> Callable[[int, int], None]:
        task, algo, _ = self.plan[index]
        started = time.perf_counter()

        def update(steps: int, total: int) -> None:
            now = time.perf_counter()
            if now - self._last < 10.0 and steps < total:
                return
            self._last = now
            k = self.plan[index][2] // max(total, 1)
            rate_steps = self.done_steps + steps * k
            rate = rate_steps / max(self.done_time + now - started, 1e-9)
            left = (total - steps) * k + sum(n for _, _, n in self.plan[index + 1 :])
            self.log(
                f"[{index + 1}/{len(self.plan)}] {task} {algo}, {k} seeds: {steps:,}/{total:,} env steps "
                f"({100 * steps / max(total, 1):.0f}%), {_fmt_time(now - started)} elapsed; "
                f"about {_fmt_time(left / max(rate, 1e-9))} left in the experiment"
            )

        return update

    def finish(self, index: int, seconds: float, trained: bool) -> None:
        if trained:
            self.done_steps += self.plan[index][2]
            self.done_time += seconds


def _checked_tasks(args: CompareArgs) -> list[str]:
    """The experiment's tasks by name; refuses tasks without a Gymnasium twin, unknown algorithms
    and counts below one."""
    import envs

    tasks = [envs.canonical(t) for t in args.tasks]  # names or Gymnasium ids; unknown ones are refused
    unscored = [t for t in tasks if t not in envs.GYMNASIUM_IDS]
    if unscored:
        raise ValueError(
            f"tasks {unscored} have no Gymnasium twin to score them in; the comparison takes "
            f"{', '.join(sorted(envs.GYMNASIUM_IDS))}"
        )
    bad_algos = [a for a in args.algos if a not in ALGOS]
    if bad_algos:
        raise ValueError(f"algos {bad_algos} are unknown; choose from {', '.join(ALGOS)}")
    if args.seeds < 1 or args.episodes < 1:
        raise ValueError(f"--seeds {args.seeds} and --episodes {args.episodes} must be >= 1")
    return tasks


def _experiment_configs(
    args: CompareArgs, tasks: Sequence[str], out: Path
) -> dict[tuple[str, str], ppo_jax.TrainConfig]:
    """Each (task, algorithm)'s config in the experiment's settings."""
    configs = {}
    for task in tasks:
        for algo in args.algos:
            over: dict[str, Any] = dict(backend=args.backend, output_dir=str(out), progress=False, seed=0)
            if args.total_timesteps:
                over["total_timesteps"] = args.total_timesteps
            cfg = experiment_config(task, algo, args.settings, **over)
            if args.quick:
                cfg = cfg.replace(**quick(cfg))
            configs[task, algo] = cfg
    return configs


def compare(args: CompareArgs, log: Callable[[str], None] = print) -> list[Entry]:
    """Runs (or continues) the experiment; returns its entries and writes its files."""
    from ppo_jax.host.sweep import SWEEP_FILE
    from ppo_jax.sweep import sweep

    tasks = _checked_tasks(args)
    out = Path(args.output_dir or f"experiments/compare_{args.settings}")
    out.mkdir(parents=True, exist_ok=True)
    episodes = 2 if args.quick else args.episodes
    configs = _experiment_configs(args, tasks, out)
    plan = [(t, a, c.num_iterations * c.batch_size * args.seeds) for (t, a), c in configs.items()]
    progress = _Progress(plan, log)
    entries: list[Entry] = []
    for index, ((task, algo), cfg) in enumerate(configs.items()):
        sweep_dir = out / f"{task}_{algo}"
        started, trained = time.perf_counter(), False
        try:
            if (
                _finished(sweep_dir)
                and json.loads((sweep_dir / "summary.json").read_text())["env_steps"]
                >= cfg.num_iterations * cfg.batch_size
            ):
                log(f"[{index + 1}/{len(plan)}] {task} {algo}: finished earlier, skipped")
            else:
                (sweep_dir / "FAILED").unlink(missing_ok=True)
                resume = sweep_dir if (sweep_dir / SWEEP_FILE).exists() else None
                log(
                    f"[{index + 1}/{len(plan)}] {task} {algo}: "
                    + ("resuming" if resume else "starting")
                    + f" {args.seeds} seeds"
                )
                trained = True
                sweep(
                    cfg,
                    args.seeds,
                    name=sweep_dir.name,
                    resume=resume,
                    progress_fn=progress.start(index),
                    log=lambda line: log("    " + line.strip()),
                )
            entries.append(_entry_of(task, algo, sweep_dir, episodes))
        except KeyboardInterrupt:
            write_results(out, entries, args)
            raise
        except Exception as err:  # the experiment goes on; the table says what happened
            message = f"{type(err).__name__}: {err}".splitlines()[0][:300]
            sweep_dir.mkdir(parents=True, exist_ok=True)
            (sweep_dir / "FAILED").write_text(traceback.format_exc())
            log(f"[{index + 1}/{len(plan)}] {task} {algo} failed ({message}); going on")
            entries.append(Entry(task, algo, f"failed: {message}"))
        progress.finish(index, time.perf_counter() - started, trained)
        write_results(out, entries, args)
    log(f"results: {out / 'results.md'}")
    return entries


def _mean_std(xs: Sequence[float]) -> str:
    if not xs:
        return "n/a"
    return f"{np.mean(xs):.1f} +- {np.std(xs):.1f}"


def write_results(out: Path, entries: Sequence[Entry], args: CompareArgs) -> None:
    """``results.md``, ``results.json`` and one learning-curve PNG per task."""
    from ppo_jax.tools import plot

    lines = [
        f"# PPO, A2C and TRPO: settings `{args.settings}`, {args.seeds} seeds, {args.backend} physics",
        "",
        "Scored in Gymnasium (v5), deterministic policy, "
        f"{2 if args.quick else args.episodes} episodes per seed; mean +- std over seeds. "
        "Wall time: the seeds of one row trained together as one compiled program.",
        "",
        "| task | algo | env steps | wall time | Gymnasium return | per seed | status | published PPO, 1M steps |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in entries:
        ok = [s for s in e.scores if s is not None]
        per_seed = ", ".join("diverged" if s is None else f"{s:.1f}" for s in e.scores) or "-"
        published = "; ".join(f"{v:,.1f} ({src})" for v, src in PUBLISHED.get(e.task, [])) if e.algo == "ppo" else ""
        lines.append(
            f"| {e.task} | {e.algo} | {e.env_steps:,} | {_fmt_time(e.wall_s)} | {_mean_std(ok)} | {per_seed} | "
            f"{e.status} | {published} |"
        )
    lines += ["", "Command: `python -m ppo_jax.compare " + " ".join(_argv(args)) + "`", ""]
    for task in dict.fromkeys(e.task for e in entries):
        runs = [
            out / f"{e.task}_{e.algo}" / name
            for e in entries
            if e.task == task and not e.status.startswith("failed")
            for name in json.loads((out / f"{e.task}_{e.algo}" / "summary.json").read_text())["names_drawn"]
        ]
        if runs:
            try:
                # one curve per algorithm, labelled by it (its settings are the table's)
                groups = [dataclasses.replace(g, label=g.config.algo) for g in plot.group_seeds(plot.load_curves(runs))]
                plot.plot_groups(groups, out / f"{task}.png", title=f"{task} ({args.settings} settings)")
                lines.append(f"![{task}]({task}.png)")
            except (ValueError, FileNotFoundError) as err:
                lines.append(f"({task}: no curves to draw: {err})")
    write_atomic(out / "results.md", "\n".join(lines) + "\n")
    write_atomic(out / "results.json", json.dumps([dataclasses.asdict(e) for e in entries], indent=2))


def _argv(args: CompareArgs) -> list[str]:
    out = ["--settings", args.settings, "--seeds", str(args.seeds)]
    if tuple(args.tasks) != TASKS:
        out += ["--tasks", *args.tasks]
    if tuple(args.algos) != ALGOS:
        out += ["--algos", *args.algos]
    if args.total_timesteps:
        out += ["--total-timesteps", str(args.total_timesteps)]
    if args.quick:
        out += ["--quick"]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    from ppo_jax.cli import enable_compilation_cache

    args = parse_command(CompareArgs, argv)
    enable_compilation_cache()
    try:
        entries = compare(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print("interrupted: run the same command again to continue", file=sys.stderr)
        return 128 + getattr(err, "signum", 2)
    return 1 if any(e.status.startswith("failed") for e in entries) else 0


def _compare(args: CompareArgs | None = None, **kwargs: Any) -> list[Entry]:
    return compare(args or CompareArgs(**kwargs))


if __name__ == "__main__":
    sys.exit(main())
else:
    make_callable(__name__, _compare)
