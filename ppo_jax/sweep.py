"""Sweeps: ``python -m ppo_jax.sweep --env E --seeds N [--<traced setting> V1 V2 ...] [--FLAG VALUE ...]``.

K = seeds x (grid of the values given) runs of one config train as **one**
compiled program: the chunk of :mod:`ppo_jax.trainer` under ``jax.vmap`` over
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
its runs' common latest checkpoint.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from envs.wrappers import _group_size
from ppo_jax._modules import make_callable
from ppo_jax.checkpoint import Checkpointer
from ppo_jax.config import TRACED_FIELDS, TrainConfig
from ppo_jax.evaluation import make_evaluator
from ppo_jax.runner import (
    EVAL_COLUMNS,
    TrainResult,
    _chunk_rows,
    _evals_from_metrics,
    _finite_check,
    _MetricsLog,
    _Signals,
    _writable,
    deterministic_policy,
    read_metrics,
)
from ppo_jax.trainer import AXIS, Trainer, TrainState, device_mesh, make_train, resolve_backend

#: Marks a run directory whose run diverged (its text says where).
DIVERGED = "DIVERGED"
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
    """What a sweep produced: one :class:`~ppo_jax.runner.TrainResult` per run (a
    diverged run's is its last finite state), their summaries, the sweep's wall time."""

    configs: list[TrainConfig]
    runs: list[TrainResult]
    summaries: list[RunSummary]
    sweep_dir: Path | None
    wall_s: float

    def table(self) -> str:
        return summary_markdown(self.summaries, self.configs[0], self.wall_s)


# --------------------------------------------------------------------------- the plan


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
    """``{env}_{algo}_s{seed}`` and each swept setting's ``name=value``."""
    parts = [f"{cfg.env}_{cfg.algo}_s{cfg.seed}"] + [f"{n}={getattr(cfg, n)!r}" for n in swept]
    return "_".join(parts)


# --------------------------------------------------------------------------- the program


@dataclasses.dataclass(frozen=True)
class _Program:
    """The K-run chunk and evaluator, laid out over the devices."""

    trainer: Trainer
    devices: tuple[Any, ...]
    k: int
    group: int  # runs vmapped together (per device); more are lax.map-ped in groups of this
    chunk: Callable[[TrainState], tuple[TrainState, dict[str, jax.Array]]]
    evaluate: Callable[[Any, Any, jax.Array], Any]

    def place(self, tree: Any) -> Any:
        if len(self.devices) == 1:
            return jax.device_put(tree, self.devices[0])
        # a jitted identity, as Trainer.place does (a device_put across host devices can hang)
        split = NamedSharding(device_mesh(self.devices), PartitionSpec(AXIS))
        return jax.jit(lambda t: t, out_shardings=jax.tree.map(lambda _: split, tree))(tree)


def _over_runs(fn: Callable[..., Any], n: int, group: int) -> Callable[..., Any]:
    """``fn`` over the leading (run) axis of its arguments: ``vmap`` in groups of ``group``."""
    if group == n:
        return jax.vmap(fn)

    def mapped(*args: Any) -> Any:
        split = lambda x: x.reshape((n // group, group) + x.shape[1:])  # noqa: E731
        out = jax.lax.map(lambda a: jax.vmap(fn)(*a), jax.tree.map(split, args))
        return jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]), out)

    return mapped


def _build(base: TrainConfig, k: int) -> _Program:
    import envs

    task = envs.make(base.env, backend=base.backend, **base.env_kwargs)
    if base.backend == "native":
        n_dev = 1
    else:
        available = len(jax.local_devices())
        n_dev = min(available, base.num_devices or available)
        while k % n_dev:
            n_dev -= 1
    local = k // n_dev
    limit = getattr(task, "max_vmap", None)
    if limit is None:
        group, inner = local, None
    else:
        group = _group_size(local, limit)
        inner = max(1, limit // group)
    # Each run steps its whole env batch on one device; the runs are spread over devices.
    trainer = make_train(base.replace(num_devices=1), task=task, max_vmap=inner)
    play = make_evaluator(
        task, trainer.networks, base.num_eval_envs, base.normalize_observations, base.episode_length, inner
    )
    chunk = _over_runs(trainer.chunk, local, group)
    evaluate = _over_runs(play, local, group)
    devices = tuple(jax.local_devices()[:n_dev])
    if n_dev > 1:
        mesh, split = device_mesh(devices), PartitionSpec(AXIS)
        chunk = jax.shard_map(chunk, mesh=mesh, in_specs=(split,), out_specs=(split, split), check_vma=False)
        evaluate = jax.shard_map(evaluate, mesh=mesh, in_specs=(split, split, split), out_specs=split, check_vma=False)
    return _Program(trainer, devices, k, group, jax.jit(chunk, donate_argnums=0), jax.jit(evaluate))


# --------------------------------------------------------------------------- the loop


def _stack(trees: Sequence[Any]) -> Any:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _run(state: Any, k: int) -> Any:
    return jax.tree.map(lambda x: x[k], state)


def _sweep_dir(base: TrainConfig, name: str | None) -> Path:
    name = name or f"sweep_{base.env}_{base.algo}_{time.strftime('%Y%m%d-%H%M%S')}"
    path = Path(base.output_dir) / name
    if (path / SWEEP_FILE).exists():
        raise FileExistsError(f"sweep directory {path} already holds a sweep; pass --resume {path} to continue it")
    return _writable(path, "sweep directory")


def sweep(
    cfg: TrainConfig,
    seeds: int | Sequence[int] = 3,
    values: Mapping[str, Sequence[Any]] | None = None,
    *,
    name: str | None = None,
    resume: str | Path | None = None,
    progress_fn: Callable[[int, int], None] | None = None,
    log: Callable[[str], None] = print,
) -> SweepResult:
    """Trains every run of :func:`plan` (``seeds``: a count from ``cfg.seed``, or the
    seeds) as one compiled program, to ``cfg.total_timesteps`` env steps each.

    Writes under ``cfg.output_dir/name`` (nothing if ``cfg.output_dir`` is ``None``).
    ``resume``: a sweep directory to continue (its ``sweep.json`` gives the runs;
    ``cfg.total_timesteps`` may be raised). ``progress_fn(env_steps, total)`` is
    called after every chunk with each run's env steps so far.
    """
    from ppo_jax.distributed import launch_settings

    if launch_settings(cfg) and cfg.num_processes != 1:
        raise ValueError(
            "a sweep runs in one process (its runs share one program there); drop --coordinator-address, "
            "--num-processes and --process-id, or train one run on several processes with ppo_jax.train"
        )
    if resume is not None:
        sweep_dir = Path(resume)
        if not (sweep_dir / SWEEP_FILE).exists():
            raise FileNotFoundError(f"--resume {sweep_dir}: no sweep there ({SWEEP_FILE} is missing)")
        spec = json.loads((sweep_dir / SWEEP_FILE).read_text())
        saved = TrainConfig.from_json(json.dumps(spec["base"]))
        base = saved.replace(total_timesteps=cfg.total_timesteps, progress=cfg.progress)
        seeds, values = spec["seeds"], spec["values"]
    else:
        base = resolve_backend(cfg, log)
        seeds = list(range(cfg.seed, cfg.seed + seeds)) if isinstance(seeds, int) else list(seeds)
        sweep_dir = _sweep_dir(base, name) if base.output_dir is not None else None
    configs = plan(base, seeds, values)
    swept = list(values or {})
    names = [run_name(c, swept) for c in configs]
    k = len(configs)
    if sweep_dir is not None:
        configs = [c.replace(output_dir=str(sweep_dir), run_name=n) for c, n in zip(configs, names, strict=True)]
        if resume is None:
            spec = {"base": json.loads(base.to_json()), "seeds": seeds, "values": values or {}, "runs": names}
            (sweep_dir / SWEEP_FILE).write_text(json.dumps(spec, indent=2))
    dirs = [sweep_dir / n if sweep_dir is not None else None for n in names]

    program = _build(base, k)
    trainer = program.trainer
    keys = [jax.random.split(jax.random.PRNGKey(c.seed)) for c in configs]
    init_keys, eval_keys = jnp.stack([a for a, _ in keys]), jnp.stack([b for _, b in keys])
    hparams = _stack([type(trainer.state_shape.hparams).from_config(c) for c in configs])

    # ---- the starting state: fresh, or every run's checkpoint at their common latest iteration
    diverged: list[str | None] = [None] * k
    checkpointers = [Checkpointer(d / "checkpoints") for d in dirs] if sweep_dir is not None else None
    start = 0
    if resume is not None and checkpointers is not None:
        for i, d in enumerate(dirs):
            if (d / DIVERGED).exists():
                diverged[i] = (d / DIVERGED).read_text().strip()
        steps = [ckpt.latest_step() for ckpt in checkpointers]
        alive_steps = [s for s, bad in zip(steps, diverged, strict=True) if not bad]
        start = min((s or 0) for s in alive_steps) if alive_steps and all(s is not None for s in alive_steps) else 0
    init = jax.jit(trainer.init)
    if start:
        assert checkpointers is not None
        states = []
        for i, ckpt in enumerate(checkpointers):
            step = start if not diverged[i] else ckpt.latest_step()
            states.append(ckpt.restore(trainer.state_shape, step) if step is not None else init(init_keys[i]))
        state = _stack(states).replace(hparams=hparams)
        log(f"resumed {sweep_dir} at iteration {start} ({start * base.batch_size:,} env steps per run)")
    else:
        # One init per run, not a vmap of it: the orthogonal initialisers' QR under vmap is
        # jaxlib's batched LAPACK, which can hang on several host devices (see max_vmap).
        state = _stack([init(key) for key in init_keys]).replace(hparams=hparams)
    state = program.place(state)
    eval_keys = program.place(eval_keys)
    for c, d in zip(configs, dirs, strict=True):
        if d is not None:
            _writable(d, "run directory")
            (d / "config.json").write_text(c.to_json())

    t0 = time.perf_counter()
    chunk = program.chunk.lower(state).compile()
    log(
        f"sweep of {k} runs ({', '.join(swept) or 'seeds'}) of {base.env} ({base.algo}): compiled in "
        f"{time.perf_counter() - t0:.1f}s ({base.num_envs} envs x {base.unroll_length} steps per run, "
        f"{len(program.devices)} device(s), runs vmapped {program.group} at a time)"
    )

    def evaluate(state: TrainState) -> list[dict[str, float]]:
        nonlocal eval_keys
        split = jax.jit(jax.vmap(jax.random.split))(eval_keys)
        eval_keys, now = program.place(split[:, 0]), program.place(split[:, 1])
        res = jax.device_get(program.evaluate(state.params["policy"], state.obs_stats, now))
        return [
            {
                "eval/return": float(np.mean(res.returns[i])),
                "eval/return_std": float(np.std(res.returns[i])),
                "eval/length": float(np.mean(res.lengths[i])),
            }
            for i in range(k)
        ]

    metric_names = sorted(chunk.out_info[1])
    columns = ["iteration", "env_steps", "wall_s", *metric_names, *EVAL_COLUMNS]
    loggers = (
        [_MetricsLog(d, columns, start if start else None, c) for c, d in zip(configs, dirs, strict=True)]
        if sweep_dir is not None
        else None
    )
    history: list[list[dict[str, Any]]] = [[] for _ in range(k)]

    def record(i: int, row: Mapping[str, Any]) -> None:
        history[i].append(dict(row))
        if loggers is not None:
            loggers[i].write(row)

    remaining = max(0, math.ceil((base.num_iterations - start) / base.iterations_per_chunk))
    if remaining:
        first = evaluate(state)
        if not start:
            for i in range(k):
                record(i, {"iteration": 0, "env_steps": 0, "wall_s": 0.0, **first[i]})

    last_saved = [start] * k

    # The live runs' iteration, counted here: a run that diverged before a resume was restored
    # from its own older checkpoint, so its state's counter lags the others'.
    it = start

    def save(state: TrainState, which: Sequence[int]) -> None:
        if checkpointers is None:
            return
        for i in which:
            if not diverged[i] and last_saved[i] != it:
                checkpointers[i].save(it, _run(state, i), {"num_devices": 1})
                last_saved[i] = it

    wall0 = time.perf_counter()
    save_clock = time.perf_counter()
    bar = None
    if base.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=remaining * base.steps_per_chunk, unit="step", unit_scale=True, desc=f"{base.env} x{k}")
    with _Signals() as signals:
        try:
            for c in range(remaining):
                with signals.deferred():
                    it0 = it
                    state, metrics = chunk(state)
                    metrics = jax.device_get(metrics)
                    is_last = c == remaining - 1
                    ev = evaluate(state) if is_last or (base.eval_every and (c + 1) % base.eval_every == 0) else None
                    wall = time.perf_counter() - wall0
                    for i in range(k):
                        if diverged[i]:
                            continue
                        mine = {name: v[i] for name, v in metrics.items()}
                        problem = _finite_check(mine, it0)
                        if problem:
                            diverged[i] = problem
                            log(
                                f"run {names[i]} diverged: {problem}; its last good checkpoint is kept, the others go on"
                            )
                            if dirs[i] is not None:
                                dirs[i].joinpath(DIVERGED).write_text(problem + "\n")
                            continue
                        for row in _chunk_rows(mine, it0, base, wall, ev[i] if ev else {}):
                            record(i, row)
                    if loggers is not None:
                        for logger in loggers:
                            logger.flush()
                    it = it0 + base.iterations_per_chunk
                    due_count = (
                        base.checkpoint_every and it // base.checkpoint_every > max(last_saved) // base.checkpoint_every
                    )
                    due_time = (
                        base.checkpoint_minutes and time.perf_counter() - save_clock >= 60 * base.checkpoint_minutes
                    )
                    if not is_last and (due_count or due_time):
                        save(state, range(k))
                        save_clock = time.perf_counter()
                    if bar is not None:
                        bar.update(base.steps_per_chunk)
                        alive = [
                            h[-1].get("episode/return", math.nan)
                            for h, d in zip(history, diverged, strict=True)
                            if not d and h
                        ]
                        finite = [r for r in alive if math.isfinite(r)]
                        if finite:
                            bar.set_postfix({"return (mean of runs)": f"{np.mean(finite):.1f}"}, refresh=False)
                    if progress_fn is not None:
                        progress_fn(it * base.batch_size, base.num_iterations * base.batch_size)
            with signals.deferred():
                save(state, range(k))
        except KeyboardInterrupt:
            with signals.deferred(reraise=False):
                params = jax.device_get(state.params)
                finite = [all(np.isfinite(x[i]).all() for x in jax.tree.leaves(params)) for i in range(k)]
                save(state, [i for i in range(k) if finite[i]])
                log(f"\ninterrupted: saved the sweep's runs; continue with --resume {sweep_dir}")
            raise
        finally:
            if bar is not None:
                bar.close()
            if loggers is not None:
                for logger in loggers:
                    logger.close()
            if checkpointers is not None:
                for ckpt in checkpointers:
                    ckpt.close()
    wall = time.perf_counter() - wall0

    # ---- results, summary and plot
    results, summaries = [], []
    host_state = jax.device_get(state)
    for i, (c, d) in enumerate(zip(configs, dirs, strict=True)):
        metrics = read_metrics(d) if d is not None else _as_arrays(history[i], columns)
        evals = _evals_from_metrics(metrics)
        returns = evals["return"]
        steps_done = int(metrics["env_steps"][-1]) if len(metrics.get("env_steps", [])) else 0
        run_state = _run(host_state, i)
        results.append(
            TrainResult(
                c,
                run_state,
                metrics,
                evals,
                d,
                deterministic_policy(trainer, run_state),
                trainer.networks,
            )
        )
        summaries.append(
            RunSummary(
                names[i],
                c.seed,
                {n: getattr(c, n) for n in swept},
                d,
                float(returns[-1]) if len(returns) else math.nan,
                float(np.max(returns)) if len(returns) else math.nan,
                steps_done,
                diverged[i],
            )
        )
    result = SweepResult(configs, results, summaries, sweep_dir, wall)
    steps = base.num_iterations * base.batch_size
    log(
        f"{k} runs x {steps:,} env steps in {wall:.0f}s ({k * (steps - start * base.batch_size) / max(wall, 1e-9):,.0f} steps/s in all)"
    )
    if sweep_dir is not None:
        write_summary(result)
        log(f"sweep directory: {sweep_dir} (summary.md, curves.png)")
    return result


def _as_arrays(rows: list[dict[str, Any]], columns: list[str]) -> dict[str, np.ndarray]:
    return {c: np.array([float(r.get(c, math.nan)) for r in rows]) for c in columns}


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


def write_summary(result: SweepResult) -> None:
    """``summary.md``, ``summary.csv`` and ``curves.png`` in the sweep directory."""
    assert result.sweep_dir is not None
    (result.sweep_dir / "summary.md").write_text(result.table())
    with (result.sweep_dir / "summary.csv").open("w", newline="") as f:
        swept = list(result.summaries[0].values)
        writer = csv.writer(f)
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
    from ppo_jax import plot

    drawn = [s.run_dir for s in result.summaries if s.run_dir is not None and math.isfinite(s.final_return)]
    runs = [dataclasses.asdict(s) | {"run_dir": str(s.run_dir)} for s in result.summaries]
    base = result.configs[0]
    record = {
        "env_steps": base.num_iterations * base.batch_size,
        "wall_s": result.wall_s,
        "runs": runs,
        "names_drawn": [d.name for d in drawn],
    }
    (result.sweep_dir / "summary.json").write_text(json.dumps(record, indent=2, default=float))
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
    from ppo_jax import train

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
        spec = Path(resume) / SWEEP_FILE
        if not spec.exists():
            raise FileNotFoundError(f"--resume {resume}: no sweep there ({SWEEP_FILE} is missing)")
        saved = TrainConfig.from_json(json.dumps(json.loads(spec.read_text())["base"]))
        total = train._flag_value(rest, "--total-timesteps")
        cfg = saved.replace(total_timesteps=int(total) if total else saved.total_timesteps)
        return cfg, [], {}, name, resume
    for flag in ("--run-name",):
        if train._flag_value(rest, flag):
            raise ValueError(f"{flag} names a single run; a sweep names its runs, use --name for the sweep directory")
    cfg = train.parse(rest)
    seeds = list(range(cfg.seed, cfg.seed + n_seeds))
    plan(cfg, seeds, values)  # refuses what cannot be swept before anything compiles
    return cfg, seeds, values, name, resume


def main(argv: Sequence[str] | None = None) -> int:
    from ppo_jax.checkpoint import CheckpointError
    from ppo_jax.train import enable_compilation_cache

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
        result = sweep(cfg, seeds, values, name=name, resume=resume)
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
