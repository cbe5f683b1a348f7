"""Sweeps: ``python -m ppo_jax.sweep --env E --seeds N [--<traced setting> V1 V2 ...] [--FLAG VALUE ...]``.

K = seeds x (grid of the values given) runs of one config train as **one**
compiled program: the chunk of :mod:`ppo_jax.core.trainer` under ``jax.vmap`` over
the runs. Sizes are static and shared; what differs between runs (the seed,
and the traced settings of :data:`ppo_jax.config.TRACED_FIELDS`: learning
rate, coefficients, gamma, lambda, KL bound, ...) is data in the stacked train
state, so nothing recompiles per run. A setting that changes the program's
shapes (``--num-envs``, network sizes, the algorithm) cannot be swept this way
and is refused; run one sweep per value.

The sweep directory holds ``sweep.json`` (what was swept), one ordinary run
directory per run (``config.json``, ``metrics.csv``, ``tb/``, checkpoints:
``ppo_jax.evaluate``, ``ppo_jax.plot`` and ``ppo_jax.train --resume`` take
each), ``summary.md`` / ``summary.csv`` (final and best evaluation returns per
run and per setting, mean +- std over seeds) and ``curves.png`` (return
against env steps and wall time, seeds of a setting as a mean +- std band).
A run's ``wall_s`` is the sweep's wall time: the K runs share it.

Width: the runs are spread over the devices when their number divides (MJX
on a multi-core CPU: one host device per core), and the environments of all
runs on one device count against the task's ``max_vmap``
(:attr:`envs.mujoco.MujocoEnv.max_vmap`): each run's env batch is stepped in
groups of ``max_vmap // runs`` and more runs than ``max_vmap`` are
``lax.map``-ped in groups. The native backend steps every env of every run in
one ``mujoco.batch`` call. What a K-wide sweep costs against K separate runs:
docs/BENCHMARKS.md, ``scripts/sweep_cost.py``.

A run whose losses or parameters become non-finite is marked diverged
(``DIVERGED`` in its directory, and in the summary); its last good checkpoint
is kept and the others go on. ``--resume SWEEP_DIR`` continues a sweep from
its runs' common latest checkpoint; where a run has none it is refused, unless
``--restart`` (every run starts again, its old files kept in ``previous-<time>/``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from ppo_jax.cli import flag_value, make_callable
from ppo_jax.config import TRACED_FIELDS, TrainConfig, check_task
from ppo_jax.host.files import write_atomic
from ppo_jax.host.sweep import SweepResult, plan, read_spec, train_sweep
from ppo_jax.tools import plot

# --------------------------------------------------------------------------- summary


def sweep(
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
    """:func:`ppo_jax.host.sweep.train_sweep` (the K runs as one program), then the sweep
    directory's ``summary.md``, ``summary.csv``, ``summary.json`` and ``curves.png``."""
    check_task(cfg)  # the task's class and its options, before the sweep directory is made
    result = train_sweep(
        cfg, seeds, values, name=name, resume=resume, restart=restart, progress_fn=progress_fn, log=log
    )
    if result.sweep_dir is not None:
        write_summary(result)
        log(f"sweep directory: {result.sweep_dir} (summary.md, curves.png)")
    return result


def write_summary(result: SweepResult) -> None:
    """``summary.md``, ``summary.csv`` and ``curves.png`` in the sweep directory."""
    assert result.sweep_dir is not None
    write_atomic(result.sweep_dir / "summary.md", result.table())
    swept = list(result.summaries[0].values)
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(["run", "seed", *swept, "env_steps", "final_return", "best_return", "diverged"])
    for s in result.summaries:
        writer.writerow(
            [
                s.name,
                s.seed,
                *(s.values[n] for n in swept),
                s.env_steps,
                s.final_return,
                s.best_return,
                s.diverged or "",
            ]
        )
    write_atomic(result.sweep_dir / "summary.csv", text.getvalue())

    drawn = [s.run_dir for s in result.summaries if s.run_dir is not None and math.isfinite(s.final_return)]
    runs = [dataclasses.asdict(s) | {"run_dir": str(s.run_dir)} for s in result.summaries]
    base = result.configs[0]
    record = {
        "env_steps": base.num_iterations * base.batch_size,
        "wall_s": result.wall_s,
        "runs": runs,
        "names_drawn": [d.name for d in drawn],
    }
    write_atomic(result.sweep_dir / "summary.json", json.dumps(record, indent=2, default=float))
    if drawn:
        groups = plot.group_seeds(plot.load_curves(drawn))
        plot.plot_groups(groups, result.sweep_dir / "curves.png", title=f"{result.configs[0].env} sweep")


# --------------------------------------------------------------------------- command line


#: Config fields that take one value (a flag of one of them given several asks for a sweep).
_SINGLE_VALUED = tuple(
    f.name for f in dataclasses.fields(TrainConfig) if f.name not in ("policy_hidden", "value_hidden", "env_kwargs")
)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def parse(argv: Sequence[str]) -> tuple[TrainConfig, list[int], dict[str, list[Any]], str | None, str | None]:
    """``(base config, seeds, swept values, sweep name, resume dir)`` from the command line.

    A traced setting given more than one value is swept; one value sets it for every run.
    ``--seeds N`` runs seeds ``--seed`` .. ``--seed + N - 1`` (default 3); ``--name``
    names the sweep directory under ``--output-dir``; ``--resume SWEEP_DIR`` continues one.
    """
    from ppo_jax.train import parse as parse_train

    argv = list(argv)
    rest: list[str] = []
    values: dict[str, list[Any]] = {}
    n_seeds, name, resume = 3, None, None
    traced = {_flag(f): f for f in TRACED_FIELDS} | {"--" + f: f for f in TRACED_FIELDS}
    i = 0
    while i < len(argv):
        arg, given = argv[i], []
        j = i + 1
        while j < len(argv) and not argv[j].startswith("--"):
            given.append(argv[j])
            j += 1
        if arg == "--seeds":
            if len(given) != 1 or not given[0].isdigit() or int(given[0]) < 1:
                raise ValueError(f"--seeds takes one positive count, got {given}")
            n_seeds = int(given[0])
        elif arg == "--name":
            name = given[0] if given else None
        elif arg == "--resume":
            resume = given[0] if given else None
        elif arg in traced and len(given) > 1:
            field = traced[arg]
            kind = bool if field == "anneal_lr" else float
            try:
                values[field] = [(v.lower() in ("true", "1", "yes")) if kind is bool else float(v) for v in given]
            except ValueError:
                raise ValueError(f"{arg} takes numbers, got {given}") from None
        elif arg.startswith("--") and arg[2:].replace("-", "_") in _SINGLE_VALUED and len(given) > 1:
            plan(TrainConfig(), [0], {arg[2:].replace("-", "_"): given})  # raises: it shapes the program
        else:
            rest += [arg, *given]
        i = j
    if resume:
        saved = _resumed_base(Path(resume), rest)
        total = flag_value(rest, "--total-timesteps")
        cfg = saved.replace(total_timesteps=int(total) if total else saved.total_timesteps)
        return cfg, [], {}, name, resume
    for flag in ("--run-name",):
        if flag_value(rest, flag):
            raise ValueError(f"{flag} names a single run; a sweep names its runs, use --name for the sweep directory")
    cfg = parse_train(rest)
    seeds = list(range(cfg.seed, cfg.seed + n_seeds))
    plan(cfg, seeds, values)  # refuses what cannot be swept before anything compiles
    return cfg, seeds, values, name, resume


def _resumed_base(sweep_dir: Path, rest: Sequence[str]) -> TrainConfig:
    """The base config of the sweep at ``sweep_dir`` (its ``sweep.json``), its task trusted only where
    the command line says so: ``--env`` with the same path, or ``--trust-task`` (``envs.trust``)."""
    import envs

    spec, where = read_spec(sweep_dir), sweep_dir / "sweep.json"
    if not isinstance(spec, dict) or not isinstance(spec.get("base"), dict):
        raise ValueError(f"{where} is not a sweep's record (a JSON object whose 'base' holds the runs' config)")
    try:
        saved = TrainConfig.from_json(json.dumps(spec["base"]), trust_task="--trust-task" in rest)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{where}: {err}") from err
    given = flag_value(rest, "--env")
    if given is not None:
        if given != saved.env:
            raise ValueError(
                f"--env {given} differs from the resumed sweep's env {saved.env!r}; drop --env to continue it"
            )
        envs.trust(saved.env)  # the user named the sweep's task
    envs.require_trusted(saved.env)
    return check_task(saved)  # the checks that need the task's class, now that it is trusted


def main(argv: Sequence[str] | None = None) -> int:
    from ppo_jax.cli import enable_compilation_cache
    from ppo_jax.host.checkpoint import CheckpointError

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__)
        print("Every flag of python -m ppo_jax.train is accepted (python -m ppo_jax.train --help).")
        return 0
    try:
        cfg, seeds, values, name, resume = parse(argv)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    try:
        result = sweep(cfg, seeds, values, name=name, resume=resume, restart=bool(resume) and "--restart" in argv)
    except (ValueError, FileNotFoundError, FileExistsError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        return 128 + getattr(err, "signum", 2)
    print(result.table())
    return 1 if all(s.diverged for s in result.summaries) else 0


def _sweep(config, seeds=3, values=None, **kwargs):
    return sweep(config, seeds, values, **kwargs)


if __name__ == "__main__":
    sys.exit(main())
else:
    make_callable(__name__, _sweep)
