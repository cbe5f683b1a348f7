"""The host loop: one loop for one run and for K stacked runs.

:func:`drive` takes the program of :func:`ppo_jax.core.program.build` (one run, K = 1, or a
sweep's K runs) and is the only place each of these lives: the starting state (fresh, or
every run's checkpoint at the live runs' common latest iteration), the evaluations, the
metrics rows and in-memory history, count- and time-based checkpoints, signals (held for
the whole loop, agreed across processes, acted on between chunks), divergence (raise for a
run, or mark the run and go on for a sweep), a lost peer process, the progress bar and the
results.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import jax
import numpy as np

from ppo_jax import algos
from ppo_jax.config import TrainConfig
from ppo_jax.core.program import Compiled, Program
from ppo_jax.core.trainer import TrainState, run_keys
from ppo_jax.host import distributed
from ppo_jax.host.checkpoint import Checkpointer
from ppo_jax.host.files import write_atomic
from ppo_jax.host.logs import (
    EVAL_COLUMNS,
    History,
    MetricsLog,
    chunk_rows,
    eval_row,
    progress_bar,
    progress_fields,
    read_metrics,
)
from ppo_jax.host.result import TrainResult, result
from ppo_jax.host.rundir import device_change, no_checkpoint_message, writable
from ppo_jax.host.signals import Interrupted, Signals

#: Marks a run directory whose run diverged in a sweep (its text says where).
DIVERGED = "DIVERGED"

Metrics = dict[str, np.ndarray]


class TrainingDiverged(RuntimeError):
    """A loss or the parameters became non-finite; the last good checkpoint is kept."""


@dataclasses.dataclass(frozen=True)
class Run:
    """One run :func:`train` trains: its config and its directory (``None``: nowhere)."""

    config: TrainConfig
    run_dir: Path | None


@dataclasses.dataclass
class Outcome:
    """What :func:`train` returns: each run's result, why each diverged (``None``: it did
    not), and the loop's wall time."""

    results: list[TrainResult]
    diverged: list[str | None]
    wall_s: float


AfterChunk = Callable[[int, list[Metrics], list[dict[str, float]] | None], None]


def finite_check(metrics: Metrics, first_iteration: int) -> str | None:
    """The first ``train/`` metric (losses, norms, the algorithm's statistics) that is not finite."""
    for k in sorted(k for k in metrics if k.startswith("train/")):
        bad = ~np.isfinite(metrics[k])
        if bad.any():
            return f"{k} became non-finite at iteration {first_iteration + int(np.argmax(bad)) + 1}"
    return None


def _diverged(problem: str, cfg: TrainConfig, checkpointer: Checkpointer | None, last_saved: int) -> TrainingDiverged:
    saved = (
        f"the last good checkpoint (iteration {last_saved}) in {checkpointer.directory} is intact"
        if checkpointer and last_saved >= 0
        else "nothing was saved"
    )
    return TrainingDiverged(f"training stopped: {problem}; {saved}. Try {algos.get(cfg.algo).DIVERGENCE_ADVICE}.")


class _Checkpoints:
    """When checkpoints are due (every ``checkpoint_every`` iterations, every
    ``checkpoint_minutes``), writing them for the live runs, and the last one of each."""

    def __init__(self, cfg: TrainConfig, checkpointers: list[Checkpointer | None], program: Program, last: int):
        self.cfg, self.checkpointers, self.program = cfg, checkpointers, program
        self.record = {"num_devices": program.devices_per_run, "num_processes": jax.process_count()}
        self.last = [last] * len(checkpointers)  # iteration of each run's last checkpoint (-1: none)
        self._time = time.perf_counter()

    def due(self, iteration: int) -> bool:
        every, minutes = self.cfg.checkpoint_every, self.cfg.checkpoint_minutes
        by_count = bool(every) and iteration // every > max(max(self.last), 0) // every
        by_time = bool(minutes) and time.perf_counter() - self._time >= 60.0 * minutes
        return by_count or by_time

    def save(self, state: TrainState, iteration: int, skip: Sequence[Any]) -> None:
        """Checkpoints ``iteration`` of every run not in ``skip`` (truthy: skipped) not saved there yet."""
        runs = [
            i for i, c in enumerate(self.checkpointers) if c is not None and not skip[i] and self.last[i] != iteration
        ]
        if runs:
            states = self.program.run_states(state)
            for i in runs:
                self.checkpointers[i].save(iteration, states[i], self.record)
                self.last[i] = iteration
        self._time = time.perf_counter()


def _start(
    program: Program, runs: Sequence[Run], checkpointers: list[Checkpointer | None], resuming: bool, log: Any
) -> tuple[TrainState, int, list[str | None]]:
    """``(state, iteration, diverged)``: fresh, or every live run's checkpoint at their
    common latest iteration (a run that diverged before: its own latest)."""
    trainer, k = program.trainer, program.k
    start, diverged = 0, [None] * k  # each run's reason for diverging (None: it did not)
    if resuming and all(c is not None for c in checkpointers):
        markers = [r.run_dir / DIVERGED if r.run_dir is not None else None for r in runs]
        diverged = [m.read_text().strip() if m is not None and m.exists() else None for m in markers]
        steps = [c.latest_step() for c in checkpointers]
        alive = [s for s, bad in zip(steps, diverged, strict=True) if not bad]
        missing = [r.run_dir for r, s, bad in zip(runs, steps, diverged, strict=True) if s is None and not bad]
        if missing or not alive:  # the commands refuse this before anything is built (rundir.open_run_dir)
            raise FileNotFoundError(no_checkpoint_message(missing[0] if missing else runs[0].run_dir))
        start = min(alive)
    init = jax.jit(trainer.init)
    fresh = [lambda r=r: init(run_keys(r.config.seed)[0]) for r in runs]  # also fills leaves a checkpoint lacks
    if start and k == 1:  # one run: its newest readable checkpoint (a damaged newer one is skipped, with a warning)
        start, state = checkpointers[0].restore_latest(trainer.state_shape, fill=fresh[0])
        return program.assemble([state], [runs[0].config]), start, diverged
    at = [(start if not diverged[i] else checkpointers[i].latest_step()) if start else None for i in range(k)]
    states = [
        fresh[i]() if s is None else checkpointers[i].restore(trainer.state_shape, s, fill=fresh[i])
        for i, s in enumerate(at)
    ]
    return program.assemble(states, [r.config for r in runs]), start, diverged


class _Records:
    """The runs' bookkeeping on the host: their logs and in-memory history, evaluations,
    divergence, last training returns and the progress bar."""

    def __init__(self, runs: Sequence[Run], compiled: Compiled, start: int, diverged: list[str | None], log: Any):
        self.runs, self.cfg, self.start, self.diverged, self.log = runs, runs[0].config, start, diverged, log
        self.k, self.primary = len(runs), distributed.is_primary()
        columns = ["iteration", "env_steps", "wall_s", *sorted(compiled.chunk.out_info[1]), *EVAL_COLUMNS]  # type: ignore[attr-defined]
        self.loggers = [
            MetricsLog(r.run_dir, columns, start if start else None, r.config)
            if r.run_dir is not None and self.primary
            else None
            for r in runs
        ]
        self.histories = [History(columns, logger) for logger in self.loggers]
        self.evals: list[list[dict[str, float]]] = []
        self.last_return = [math.nan] * self.k
        self.bar: Any = None

    def live(self) -> list[int]:
        return [i for i in range(self.k) if not self.diverged[i]]

    def first_evaluation(self, evaluation: list[dict[str, float]], chunks: int) -> None:
        """The evaluation before the first chunk (a row of its own on a fresh start), and the bar."""
        self.evals.append(evaluation)
        mean = _mean([evaluation[i]["eval/return"] for i in self.live()])
        self.log(
            f"evaluation at {self.start * self.cfg.batch_size:,} env steps: return {mean:.2f}"
            + (f" (mean of {self.k} runs)" if self.k > 1 else "")
        )
        if not self.start:
            for h, e in zip(self.histories, evaluation, strict=True):
                h.record({"iteration": 0, "env_steps": 0, "wall_s": 0.0, **e})
        desc = self.cfg.env + (f" x{self.k}" if self.k > 1 else "")
        self.bar = progress_bar(self.cfg, chunks, desc) if self.primary else None

    def check(
        self, metrics: list[Metrics], first_iteration: int, raises: Callable[[int, str], Exception] | None
    ) -> None:
        """Marks each live run whose metrics went non-finite (``raises(run, problem)``: the
        error to raise instead)."""
        for i in self.live():
            problem = finite_check(metrics[i], first_iteration)
            if problem and raises is not None:
                raise raises(i, problem)
            if problem:
                self.diverged[i] = problem
                run_dir = self.runs[i].run_dir
                self.log(f"run {run_dir or i} diverged: {problem}; its last good checkpoint is kept, the others go on")
                if run_dir is not None and self.primary:
                    write_atomic(run_dir / DIVERGED, problem + "\n")

    def record(
        self, metrics: list[Metrics], first_iteration: int, wall: float, evaluation: list[dict[str, float]] | None
    ) -> None:
        """The chunk's rows of every live run (the evaluation, if any, on the last)."""
        if evaluation is not None:
            self.evals.append(evaluation)
        for i in self.live():
            for row in chunk_rows(metrics[i], first_iteration, self.cfg, wall, evaluation[i] if evaluation else {}):
                self.histories[i].record(row)
            finished = np.asarray(metrics[i]["episode/count"]) > 0
            if finished.any():
                self.last_return[i] = float(np.asarray(metrics[i]["episode/return"])[finished][-1])
        for logger in self.loggers:
            if logger is not None:
                logger.flush()

    def progress(self, iteration: int, wall: float, metrics: list[Metrics]) -> None:
        if self.bar is None:
            return
        live = self.live() or list(range(self.k))
        fields = progress_fields(
            (iteration - self.start) * self.cfg.batch_size / max(wall, 1e-9),
            _mean([self.last_return[i] for i in live]),
            _mean([float(np.asarray(metrics[i]["rollout/reward"])[-1]) for i in live]),
            _mean([self.evals[-1][i]["eval/return"] for i in live]) if self.evals else math.nan,
        )
        self.bar.update(self.cfg.steps_per_chunk)
        self.bar.set_postfix(fields, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        for logger in self.loggers:
            if logger is not None:
                logger.close()

    def results(self, program: Program, state: TrainState) -> list[TrainResult]:
        out = []
        for r, run_state, history in zip(self.runs, program.host_states(state), self.histories, strict=True):
            metrics = read_metrics(r.run_dir) if r.run_dir is not None and self.primary else history.arrays()
            out.append(result(r.config, program.trainer, run_state, metrics, r.run_dir))
        return out


def _prepare(
    program: Program, runs: Sequence[Run], home: Path | None, resuming: bool, changes: Sequence[str], log: Any
) -> Any:
    """``(checkpointers, state, start, diverged, compiled)``: the starting state (logged
    when resumed), each run's ``config.json``, the compiled program."""
    cfg, k = runs[0].config, program.k
    if not resuming:  # first, so that a run killed while it starts is one --resume finds (not a taken directory)
        _write_configs(runs)
    checkpointers = [Checkpointer(r.run_dir / "checkpoints", log=log) if r.run_dir is not None else None for r in runs]
    state, start, diverged = _start(program, runs, checkpointers, resuming, log)
    if start:
        new = f"; new values: {', '.join(changes)}" if changes else ""
        log(f"resumed {home} at iteration {start} ({start * cfg.batch_size:,} env steps{' per run' * (k > 1)}){new}")
        if note := device_change(checkpointers[0].metadata(start), program.devices_per_run):
            log(f"note: {note}")
    if resuming:  # once the checkpoint restored: a refused resume leaves config.json as it was
        _write_configs(runs)
    compiled = program.compile(state, [run_keys(r.config.seed)[1] for r in runs])
    log(compiled.message)
    return checkpointers, state, start, diverged, compiled


def _write_configs(runs: Sequence[Run]) -> None:
    """Each run's ``config.json``, without the launch settings (each process's own) or ``restart``."""
    for r in (r for r in runs if r.run_dir is not None and distributed.is_primary()):
        launchless = r.config.replace(restart=False, **dict.fromkeys(distributed.LAUNCH_FIELDS))
        write_atomic(writable(r.run_dir, "run directory") / "config.json", launchless.to_json())


def evaluate(compiled: Compiled, state: TrainState) -> list[dict[str, float]]:
    """One row of ``eval/`` values per run."""
    return [eval_row(e.returns, e.lengths) for e in compiled.evaluate(state)]


@dataclasses.dataclass
class _Position:
    """Where the runs are: their state (donated to each chunk) and the live runs' iteration
    (a diverged run restored from an older checkpoint lags)."""

    state: TrainState
    iteration: int


def drive(
    program: Program,
    runs: Sequence[Run],
    *,
    home: Path | None = None,
    resuming: bool = False,
    on_divergence: Literal["raise", "mark"] = "raise",
    changes: Sequence[str] = (),
    after_chunk: AfterChunk | None = None,
    log: Callable[[str], None] = print,
) -> Outcome:
    """Trains ``runs`` (``program.k`` of them, sharing ``runs[0].config``'s sizes) to its
    ``total_timesteps``, or continues them (``resuming``). ``home``: the directory ``--resume``
    takes (the sweep's; by default the one run's).

    ``changes``: the traced settings a resume changes (logged). ``after_chunk(iteration,
    each run's metrics, each run's evaluation or None)`` is called after every chunk.
    """
    t_setup = time.perf_counter()
    cfg = runs[0].config
    home = home or runs[0].run_dir
    checkpointers, state, start, diverged, compiled = _prepare(program, runs, home, resuming, changes, log)
    chunks = max(0, math.ceil((cfg.num_iterations - start) / cfg.iterations_per_chunk))
    at = _Position(state, start)
    saves = _Checkpoints(cfg, checkpointers, program, start if start else -1)
    raises = None
    if on_divergence == "raise":
        raises = lambda i, problem: _diverged(problem, cfg, checkpointers[i], saves.last[i])  # noqa: E731
    lost = False
    with Signals() as signals:
        records = _Records(runs, compiled, start, diverged, log)
        try:
            if chunks:
                records.first_evaluation(evaluate(compiled, state), chunks)
            wall0 = time.perf_counter()
            _train_chunks(program, compiled, at, chunks, records, saves, signals, raises, after_chunk)
        except KeyboardInterrupt as err:
            with signals.deferred(reraise=False):  # a second Ctrl-C or SIGTERM does not cut the save
                log("\n" + _save_interrupted(program, saves, at.state, at.iteration, diverged, err, home))
            raise
        except (jax.errors.JaxRuntimeError, ValueError) as err:
            if not distributed.lost_peer(err):
                raise
            lost = True
            raise _process_lost(err, saves, home) from err
        finally:
            records.close()
            for ckpt in checkpointers:
                if ckpt is not None and not lost:  # closing syncs with the other processes
                    ckpt.close()
    wall = time.perf_counter() - wall0
    _log_summary(records, program.k, cfg, start, at.iteration, wall, time.perf_counter() - t_setup - wall, log)
    return Outcome(records.results(program, at.state), diverged, wall)


def _train_chunks(
    program: Program,
    compiled: Compiled,
    at: _Position,
    chunks: int,
    records: _Records,
    saves: _Checkpoints,
    signals: Signals,
    raises: Callable[[int, str], Exception] | None,
    after_chunk: AfterChunk | None,
) -> None:
    """The chunks, each followed by its checks, evaluation, rows, save and signals. Signals are
    held throughout and act between chunks, once every process knows of them (a process that
    stopped alone would leave the others in a collective)."""
    cfg, wall0 = records.cfg, time.perf_counter()
    with signals.deferred(reraise=False):
        for c in range(chunks):
            it0, is_last = at.iteration, c == chunks - 1
            at.state, metrics = compiled.chunk(at.state)  # donates its input: a signal must not land in between
            metrics = jax.device_get(metrics)
            per_run = [program.run_metrics(metrics, i) for i in range(program.k)]
            records.check(per_run, it0, raises)
            due = is_last or (cfg.eval_every and (c + 1) % cfg.eval_every == 0)
            evaluation = evaluate(compiled, at.state) if due else None
            wall = time.perf_counter() - wall0
            records.record(per_run, it0, wall, evaluation)
            at.iteration = it0 + cfg.iterations_per_chunk
            # One small collective per chunk: any process's signal, process 0's clock.
            flags = distributed.agree([signals.take() or 0, saves.due(at.iteration)])
            if flags[:, 0].any():
                raise Interrupted(int(flags[:, 0][flags[:, 0] > 0][0]))
            if not is_last and flags[0, 1]:
                saves.save(at.state, at.iteration, records.diverged)
            records.progress(at.iteration, wall, per_run)
            if after_chunk is not None:
                after_chunk(at.iteration, per_run, evaluation)
        saves.save(at.state, at.iteration, records.diverged)
    signum = signals.take()  # one that came during the last save: the runs are saved and done
    if signum is not None:
        raise Interrupted(signum)


def _log_summary(
    records: _Records, k: int, cfg: TrainConfig, start: int, it: int, wall: float, setup: float, log: Any
) -> None:
    steps = (it - start) * cfg.batch_size
    if k == 1 and len(records.evals) > 1:
        first, last = records.evals[0][0]["eval/return"], records.evals[-1][0]["eval/return"]
        log(
            f"first evaluation return {first:.2f} -> last {last:.2f} ({steps:,} env steps in {wall:.0f}s, "
            f"{steps / max(wall, 1e-9):,.0f} steps/s; setup+compile {setup:.0f}s)"
        )
    elif k > 1:
        rate = k * steps / max(wall, 1e-9)
        log(f"{k} runs x {it * cfg.batch_size:,} env steps in {wall:.0f}s ({rate:,.0f} steps/s in all)")


def _process_lost(err: BaseException, saves: _Checkpoints, where: Path | None) -> distributed.ProcessLost:
    ckpt = saves.checkpointers[0]
    # What is on disk, not what this process last saved: the peer may have died inside a save.
    last = ckpt.committed_latest() if ckpt is not None else None
    kept = (
        f"the last checkpoint (iteration {last}) in {ckpt.directory} is intact; continue with --resume {where}"
        if ckpt is not None and last is not None
        else "nothing was saved"
    )
    return distributed.ProcessLost(
        f"a collective with the other processes failed, so another process of the run has stopped "
        f"(see its output); {kept}. ({str(err).splitlines()[0]})"
    )


def _mean(xs: Sequence[float]) -> float:
    finite = [x for x in xs if math.isfinite(x)]
    return float(np.mean(finite)) if finite else math.nan


def _save_interrupted(
    program: Program,
    saves: _Checkpoints,
    state: TrainState,
    iteration: int,
    diverged: Sequence[str | None],
    err: BaseException,
    where: Path | None,
) -> str:
    """Saves the live runs whose parameters are finite (whole: signals land between
    chunks); says what was kept."""
    why = f"interrupted by {err.args[0]}" if isinstance(err, Interrupted) else "interrupted"
    if all(c is None for c in saves.checkpointers):
        return f"{why}: nothing saved (no output directory)"
    params = [s.params for s in program.host_states(state)]
    finite = [all(np.isfinite(x).all() for x in jax.tree.leaves(p)) for p in params]
    ok = [f and not d for f, d in zip(finite, diverged, strict=True)]
    if any(ok):
        saves.save(state, iteration, [not o for o in ok])
        of = f" of {sum(ok)} of {program.k} runs" if program.k > 1 and not all(ok) else ""
        return f"{why}: saved iteration {iteration}{of}; continue with --resume {where}"
    last = max(saves.last)
    kept = f"the last checkpoint (iteration {last}) is kept" if last >= 0 else "nothing was saved"
    return f"{why}: {kept}; continue with --resume {where}"
