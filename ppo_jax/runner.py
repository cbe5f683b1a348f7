"""The host loop: compiled chunks, evaluation, logs, checkpoints and resume.

Nothing here runs inside the compiled program; the loop calls the compiled
chunk, then turns its stacked metrics into floats for the logs.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import secrets
import signal
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ppo_jax import distributed
from ppo_jax.checkpoint import Checkpointer, CheckpointError
from ppo_jax.config import STATIC_FIELDS, TRACED_FIELDS, TrainConfig
from ppo_jax.evaluation import make_evaluator, make_policy
from ppo_jax.networks import Networks
from ppo_jax.trainer import Trainer, TrainState, make_train, resolve_backend

ProgressFn = Callable[[int, Mapping[str, float]], None]


class TrainingDiverged(RuntimeError):
    """A loss or the parameters became non-finite; the last good checkpoint is kept."""


@dataclasses.dataclass
class TrainResult:
    """What a run produced.

    Attributes:
      config: the run's configuration.
      state: the final :class:`~ppo_jax.trainer.TrainState`.
      metrics: per-iteration metrics, each ``float64[num_iterations]``, plus
        ``iteration`` and ``env_steps``.
      evals: evaluations: ``env_steps``, ``return`` (mean), ``return_std``, ``length``.
      run_dir: where logs and checkpoints were written (``None`` if nowhere).
      policy: deterministic ``policy(obs) -> action`` with the normaliser
        inside; ``obs`` is ``[obs_size]`` or ``[N, obs_size]``.
      networks: the policy and value modules ``state.params`` belong to, and the
        action box (for a policy of one's own, e.g. :mod:`ppo_jax.export`'s).
    """

    config: TrainConfig
    state: TrainState
    metrics: dict[str, np.ndarray]
    evals: dict[str, np.ndarray]
    run_dir: Path | None
    policy: Callable[[Any], np.ndarray]
    networks: Networks

    @property
    def env_steps(self) -> int:
        return int(self.state.iteration) * self.config.batch_size


def deterministic_policy(trainer: Trainer, state: TrainState) -> Callable[[Any], np.ndarray]:
    """Binds the final parameters and normaliser into a jitted ``policy(obs) -> action``."""
    apply = jax.jit(make_policy(trainer.networks, trainer.config.normalize_observations))
    params, stats = state.params["policy"], state.obs_stats

    def policy(obs: Any) -> np.ndarray:
        return np.asarray(apply(params, stats, jnp.asarray(obs, jnp.float32)))

    return policy


# --------------------------------------------------------------------------- run directory


class Interrupted(KeyboardInterrupt):
    """Training was stopped by a signal (SIGINT: Ctrl-C, or SIGTERM) and saved where it was."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Signals:
    """SIGINT and SIGTERM raise :class:`Interrupted` in the main thread, except inside
    :meth:`deferred` (a checkpoint being written, a chunk being handed its state): there
    they are held and raised when the block ends, so no write is cut and no state lost."""

    def __init__(self) -> None:
        self._previous: dict[int, Any] = {}
        self._holding = False
        self._pending: int | None = None

    def __enter__(self) -> _Signals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def take(self) -> int | None:
        """The signal held (and no longer held), or ``None``."""
        signum, self._pending = self._pending, None
        return signum

    def _handle(self, signum: int, frame: Any) -> None:
        if self._holding:
            self._pending = signum
        else:
            raise Interrupted(signum)

    @contextlib.contextmanager
    def deferred(self, reraise: bool = True) -> Iterator[None]:
        """Holds signals during the block; raises a held one after it (with ``reraise``)."""
        holding, self._holding = self._holding, True
        try:
            yield
        finally:
            self._holding = holding
        if reraise and not holding and self._pending is not None:
            signum, self._pending = self._pending, None
            raise Interrupted(signum)


def _writable(directory: Path, what: str) -> Path:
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


def _new_run_dir(cfg: TrainConfig) -> Path:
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
    return _writable(run_dir, "run directory")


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


def _start_wandb(cfg: TrainConfig, run_dir: Path) -> Any:
    """A Weights & Biases run for ``run_dir`` (continued on resume: its id is kept in
    ``run_dir/wandb_id``); files go under ``run_dir/wandb``."""
    import wandb

    id_file = run_dir / "wandb_id"
    run_id = id_file.read_text().strip() if id_file.exists() else secrets.token_hex(4)
    id_file.write_text(run_id)
    return wandb.init(
        project=cfg.wandb_project,
        name=run_dir.name,
        id=run_id,
        resume="allow",
        dir=str(run_dir),
        config=json.loads(cfg.to_json()),
    )


def check_wandb(cfg: TrainConfig) -> None:
    """Raises ``ValueError`` if ``cfg.wandb`` cannot log (before anything compiles)."""
    if not cfg.wandb:
        return
    if cfg.output_dir is None and not cfg.resume:
        raise ValueError("wandb=True logs beside the run directory; set output_dir (or drop --wandb)")
    try:
        import wandb  # noqa: F401
    except ImportError as err:
        raise ValueError("--wandb needs Weights & Biases: pip install 'ppo-jax[wandb]' (or drop --wandb)") from err


class _MetricsLog:
    """``metrics.csv`` (one row per iteration), TensorBoard events and, with ``cfg.wandb``,
    Weights & Biases."""

    def __init__(self, run_dir: Path, columns: list[str], resume_iteration: int | None, cfg: TrainConfig):
        self.path = run_dir / "metrics.csv"
        self.columns = columns
        rows: list[dict[str, str]] = []
        if resume_iteration is not None and self.path.exists():
            with self.path.open() as f:  # keep the rows up to the checkpoint, drop any after it
                rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= resume_iteration]
        self._file = self.path.open("w", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=columns, extrasaction="ignore")
        self._writer.writeheader()
        self._writer.writerows(rows)
        self._file.flush()
        from tensorboardX import SummaryWriter

        self._tb = SummaryWriter(str(run_dir / "tb"))
        self._wandb = _start_wandb(cfg, run_dir) if cfg.wandb else None

    def write(self, row: Mapping[str, float]) -> None:
        self._writer.writerow(
            {k: ("" if not math.isfinite(v) else repr(float(v))) if isinstance(v, float) else v for k, v in row.items()}
        )
        step = int(row["env_steps"])
        scalars = {k: v for k, v in row.items() if "/" in k and isinstance(v, float) and math.isfinite(v)}
        for k, v in scalars.items():
            self._tb.add_scalar(k, v, step)
        if self._wandb is not None:
            self._wandb.log({**scalars, "iteration": row["iteration"], "wall_s": row["wall_s"]}, step=step)

    def flush(self) -> None:
        self._file.flush()
        self._tb.flush()

    def close(self) -> None:
        self._file.close()
        self._tb.close()
        if self._wandb is not None:
            self._wandb.finish()


def read_metrics(run_dir: str | Path) -> dict[str, np.ndarray]:
    """Reads ``metrics.csv`` into float arrays (missing values as NaN)."""
    with (Path(run_dir) / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) if r[k] != "" else np.nan for r in rows]) for k in rows[0]}


# --------------------------------------------------------------------------- the loop

EVAL_COLUMNS = ("eval/return", "eval/return_std", "eval/length")


def _finite_check(metrics: Mapping[str, np.ndarray], first_iteration: int) -> str | None:
    """The first ``train/`` metric (losses, norms, the algorithm's statistics) that is not finite."""
    for k in sorted(k for k in metrics if k.startswith("train/")):
        bad = ~np.isfinite(metrics[k])
        if bad.any():
            return f"{k} became non-finite at iteration {first_iteration + int(np.argmax(bad)) + 1}"
    return None


def _evals_from_metrics(metrics: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    keep = np.isfinite(metrics.get("eval/return", np.array([])))
    out = {"env_steps": metrics["env_steps"][keep]} if keep.any() else {"env_steps": np.array([])}
    for k in ("return", "return_std", "length"):
        out[k] = metrics[f"eval/{k}"][keep] if keep.any() else np.array([])
    return out


def _open_run_dir(cfg: TrainConfig) -> tuple[Path | None, TrainConfig | None]:
    """``(run directory or None, the resumed run's saved config or None)``; refuses a
    resume that cannot work."""
    if not cfg.resume:
        return (_new_run_dir(cfg) if cfg.output_dir is not None else None), None
    resume_dir = Path(cfg.resume)
    if not (resume_dir / "config.json").exists():
        raise FileNotFoundError(
            f"--resume {resume_dir}: no run there (config.json is missing); pass a run directory made by ppo_jax.train"
        )
    saved = TrainConfig.load(resume_dir / "config.json")
    check_resumable(saved, cfg)
    return _writable(resume_dir, "resumed run directory"), saved


def _restore(trainer: Trainer, checkpointer: Checkpointer) -> TrainState:
    """The latest checkpoint, with the config's traced settings (their new values apply)."""
    state = checkpointer.restore(trainer.state_shape)
    return state.replace(hparams=type(state.hparams).from_config(trainer.config))


def _device_change(saved: Mapping[str, Any], trainer: Trainer) -> str | None:
    """What resuming on another device count changes (``None`` if the count is the same,
    or the checkpoint does not record it)."""
    before, now = saved.get("num_devices"), len(trainer.devices)
    if before is None or before == now:
        return None
    how = f"pass --num-devices {before}" if jax.process_count() == 1 else f"run it on {before} devices in all"
    return (
        f"the checkpoint was saved from {before} device(s) and the run goes on with {now}: each device "
        "draws its own actions and minibatches, so from here the random streams differ from those of "
        f"an uninterrupted run (the algorithm does not); {how} to continue it bit for bit"
    )


class _Evaluator:
    """The compiled evaluator of the deterministic policy; a fresh key each call."""

    def __init__(self, trainer: Trainer, state: TrainState, key: jax.Array):
        cfg = trainer.config
        play = make_evaluator(
            trainer.env.unwrapped, trainer.networks, cfg.num_eval_envs, cfg.normalize_observations, cfg.episode_length
        )
        self._compiled = jax.jit(play).lower(state.params["policy"], state.obs_stats, key).compile()
        self._key = key

    def __call__(self, state: TrainState) -> dict[str, float]:
        self._key, k = jax.random.split(self._key)
        res = jax.device_get(self._compiled(state.params["policy"], state.obs_stats, k))
        return {
            "eval/return": float(np.mean(res.returns)),
            "eval/return_std": float(np.std(res.returns)),
            "eval/length": float(np.mean(res.lengths)),
        }


class _History:
    """Every row logged in this process (for a run without a directory) and the run's logs."""

    def __init__(self, columns: list[str], logger: _MetricsLog | None):
        self.columns, self.logger = columns, logger
        self.values: dict[str, list[float]] = {k: [] for k in columns}

    def record(self, row: Mapping[str, Any]) -> None:
        for k in self.columns:
            self.values[k].append(float(row.get(k, math.nan)))
        if self.logger is not None:
            self.logger.write(row)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.values.items()}


def _chunk_rows(
    metrics: Mapping[str, np.ndarray], first_iteration: int, cfg: TrainConfig, wall: float, ev: Mapping[str, float]
) -> list[dict[str, Any]]:
    """One row per iteration of a chunk; the evaluation (if any) on the last."""
    n = cfg.iterations_per_chunk
    rows = []
    for i in range(n):
        it = first_iteration + i + 1
        row: dict[str, Any] = {"iteration": it, "env_steps": it * cfg.batch_size, "wall_s": wall}
        row.update({k: float(v[i]) for k, v in metrics.items()})
        if row["episode/count"] == 0:  # no episode ended in this iteration
            row["episode/return"] = row["episode/length"] = math.nan
        row.update(ev if i == n - 1 else dict.fromkeys(EVAL_COLUMNS, math.nan))
        rows.append(row)
    return rows


def _diverged(problem: str, checkpointer: Checkpointer | None, last_saved: int) -> TrainingDiverged:
    saved = (
        f"the last good checkpoint (iteration {last_saved}) in {checkpointer.directory} is intact"
        if checkpointer and last_saved >= 0
        else "nothing was saved"
    )
    return TrainingDiverged(
        f"training stopped: {problem}; {saved}. "
        "Try a lower --learning-rate, a lower --max-grad-norm (or --target-kl for trpo), or --reward-scale below 1."
    )


def _progress_bar(cfg: TrainConfig, chunks: int) -> Any:
    if not cfg.progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=chunks * cfg.steps_per_chunk, unit="step", unit_scale=True, dynamic_ncols=True, desc=cfg.env)


def _progress_fields(
    rate: float, episode_return: float, metrics: Mapping[str, np.ndarray], evals: list[dict[str, float]]
) -> dict[str, str]:
    """The progress bar's fields: speed, the last training episode's return (until one has
    ended, the mean reward per step so far) and the latest evaluation."""
    fields = {"steps/s": f"{rate:,.0f}"}
    if math.isfinite(episode_return):
        fields["return"] = f"{episode_return:.1f}"
    else:
        fields["episodes"] = "none ended yet"
        fields["reward/step"] = f"{float(np.asarray(metrics['rollout/reward'])[-1]):.3f}"
    if evals:
        fields["eval"] = f"{evals[-1]['eval/return']:.1f}"
    return fields


class _Saves:
    """When checkpoints are due (every ``checkpoint_every`` iterations, every
    ``checkpoint_minutes``), writing them with the device count, and the last one written."""

    def __init__(self, cfg: TrainConfig, checkpointer: Checkpointer | None, num_devices: int, last: int):
        self.cfg, self.checkpointer, self.num_devices = cfg, checkpointer, num_devices
        self.last = last  # iteration of the last checkpoint (-1: none)
        self._time = time.perf_counter()

    def due(self, iteration: int) -> bool:
        every, minutes = self.cfg.checkpoint_every, self.cfg.checkpoint_minutes
        by_count = bool(every) and iteration // every > max(self.last, 0) // every
        by_time = bool(minutes) and time.perf_counter() - self._time >= 60.0 * minutes
        return by_count or by_time

    def save(self, state: TrainState) -> None:
        if self.checkpointer is not None:
            record = {"num_devices": self.num_devices, "num_processes": jax.process_count()}
            self.checkpointer.save(int(state.iteration), state, record)
            self.last = int(state.iteration)
        self._time = time.perf_counter()

    def on_interrupt(self, state: TrainState, err: BaseException, run_dir: Path | None) -> str:
        """Saves ``state`` (whole: signals land between chunks) if it is finite; says what was kept."""
        why = f"interrupted by {err.args[0]}" if isinstance(err, Interrupted) else "interrupted"
        if self.checkpointer is None:
            return f"{why}: nothing saved (no output directory)"
        if all(np.isfinite(x).all() for x in jax.tree.leaves(distributed.to_host(state.params))):
            if int(state.iteration) != self.last:
                self.save(state)
            return f"{why}: saved iteration {int(state.iteration)}; continue with --resume {run_dir}"
        kept = f"the last checkpoint (iteration {self.last}) is kept" if self.last >= 0 else "nothing was saved"
        return f"{why}: {kept}; continue with --resume {run_dir}"


def run(cfg: TrainConfig, progress_fn: ProgressFn | None = None, *, log: Callable[[str], None] = print) -> TrainResult:
    """Trains ``cfg`` to ``cfg.total_timesteps`` (continuing ``cfg.resume`` if set).

    ``progress_fn(env_steps, metrics)`` is called after every compiled chunk
    with the chunk's last iteration's metrics (``train/``, ``episode/``,
    ``env/`` prefixes) and, when one ran, the evaluation (``eval/``).

    With several processes (``cfg``'s launch settings, or a cluster launcher; see
    :mod:`ppo_jax.distributed`) every process calls this: process 0 writes the logs,
    ``log``s and shows the progress bar, every process writes its share of each
    checkpoint and calls ``progress_fn``, and each gets the whole final state.
    """
    check_wandb(cfg)
    distributed.initialize(cfg)
    primary = distributed.is_primary()
    if not primary:
        log = lambda _: None  # noqa: E731
    cfg = resolve_backend(cfg, log)
    run_dir, saved = _open_run_dir(cfg)
    resuming = saved is not None
    trainer = make_train(cfg)
    checkpointer = Checkpointer(run_dir / "checkpoints") if run_dir is not None else None

    # ---- the starting state
    t_setup = time.perf_counter()
    init_key, eval_key = jax.random.split(jax.random.PRNGKey(cfg.seed))
    if saved is not None:
        assert checkpointer is not None
        state = _restore(trainer, checkpointer)
        it = int(state.iteration)
        changed = traced_changes(saved, cfg)
        log(
            f"resumed {run_dir} at iteration {it} ({it * cfg.batch_size:,} env steps)"
            + (f"; new values: {', '.join(changed)}" if changed else "")
        )
        devices = _device_change(checkpointer.metadata(), trainer)
        if devices:
            log(f"note: {devices}")
    else:
        state = jax.jit(trainer.init)(init_key)
    state = trainer.place(state)  # the env batch split over trainer.devices
    if run_dir is not None and primary:  # without the launch settings, which are each process's own
        (run_dir / "config.json").write_text(cfg.replace(**dict.fromkeys(distributed.LAUNCH_FIELDS)).to_json())

    # ---- compile the chunk and the evaluator
    t0 = time.perf_counter()
    chunk = trainer.compile_chunk(state)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    evaluator = _Evaluator(trainer, state, eval_key)
    log(
        f"{cfg.env} ({cfg.algo}): compiled the training chunk in {compile_s:.1f}s and the evaluator in "
        f"{time.perf_counter() - t0:.1f}s ({cfg.num_envs} envs x {cfg.unroll_length} steps, "
        f"{cfg.iterations_per_chunk} iterations per chunk"
        f"{f', on {len(trainer.devices)} devices' if len(trainer.devices) > 1 else ''}"
        f"{f' of {jax.process_count()} processes' if jax.process_count() > 1 else ''})"
    )

    # ---- logs
    start_iteration = int(state.iteration)
    metric_names = sorted(chunk.out_info[1])
    columns = ["iteration", "env_steps", "wall_s", *metric_names, *EVAL_COLUMNS]
    logger = (
        _MetricsLog(run_dir, columns, start_iteration if resuming else None, cfg)
        if run_dir is not None and primary
        else None
    )
    history = _History(columns, logger)
    remaining = max(0, math.ceil((cfg.num_iterations - start_iteration) / cfg.iterations_per_chunk))
    evals = [evaluator(state)] if remaining else []
    if evals:
        log(f"evaluation at {start_iteration * cfg.batch_size:,} env steps: return {evals[0]['eval/return']:.2f}")
        if not resuming:  # the starting point, as a row of its own
            history.record(
                {"iteration": start_iteration, "env_steps": start_iteration * cfg.batch_size, "wall_s": 0.0, **evals[0]}
            )

    # ---- the loop: a chunk, its checks, its evaluation, its rows, a checkpoint when due
    bar = _progress_bar(cfg, remaining) if primary else None
    wall0 = time.perf_counter()
    saves = _Saves(cfg, checkpointer, len(trainer.devices), start_iteration if resuming else -1)
    last_episode_return = math.nan
    lost = False

    with _Signals() as signals:
        try:
            # Signals are held throughout and act between chunks, once every process knows of
            # them (a process that stopped alone would leave the others in a collective).
            with signals.deferred(reraise=False):
                for c in range(remaining):
                    it0 = int(state.iteration)
                    state, metrics = chunk(state)  # donates its input: a signal must not land in between
                    metrics = jax.device_get(metrics)
                    problem = _finite_check(metrics, it0)
                    if problem:
                        raise _diverged(problem, checkpointer, saves.last)
                    is_last = c == remaining - 1
                    ev = evaluator(state) if is_last or (cfg.eval_every and (c + 1) % cfg.eval_every == 0) else {}
                    if ev:
                        evals.append(ev)
                    wall = time.perf_counter() - wall0
                    for row in _chunk_rows(metrics, it0, cfg, wall, ev):
                        history.record(row)
                    if logger is not None:
                        logger.flush()
                    finished = np.asarray(metrics["episode/count"]) > 0
                    if finished.any():
                        last_episode_return = float(np.asarray(metrics["episode/return"])[finished][-1])
                    iteration = int(state.iteration)
                    # One small collective per chunk: any process's signal, process 0's clock.
                    flags = distributed.agree([signals.take() or 0, saves.due(iteration)])
                    if flags[:, 0].any():
                        raise Interrupted(int(flags[:, 0][flags[:, 0] > 0][0]))
                    if not is_last and flags[0, 1]:
                        saves.save(state)
                    if bar is not None:
                        bar.update(cfg.steps_per_chunk)
                        rate = (iteration - start_iteration) * cfg.batch_size / max(wall, 1e-9)
                        bar.set_postfix(_progress_fields(rate, last_episode_return, metrics, evals), refresh=False)
                    if progress_fn is not None:
                        progress_fn(iteration * cfg.batch_size, {**{k: float(v[-1]) for k, v in metrics.items()}, **ev})
                saves.save(state)
            signum = signals.take()  # one that came during the last save: the run is saved and done
            if signum is not None:
                raise Interrupted(signum)
        except KeyboardInterrupt as err:
            with signals.deferred(reraise=False):  # a second Ctrl-C or SIGTERM does not cut the save
                log("\n" + saves.on_interrupt(state, err, run_dir))
            raise
        except (jax.errors.JaxRuntimeError, ValueError) as err:
            if not distributed.lost_peer(err):
                raise
            lost = True
            kept = (
                f"the last checkpoint (iteration {saves.last}) in {checkpointer.directory} is intact; "
                f"continue with --resume {run_dir}"
                if checkpointer is not None and saves.last >= 0
                else "nothing was saved"
            )
            raise distributed.ProcessLost(
                f"a collective with the other processes failed, so another process of the run has stopped "
                f"(see its output); {kept}. ({str(err).splitlines()[0]})"
            ) from err
        finally:
            if bar is not None:
                bar.close()
            if logger is not None:
                logger.close()
            if checkpointer is not None and not lost:  # closing syncs with the other processes
                checkpointer.close()

    wall = time.perf_counter() - wall0
    steps = (int(state.iteration) - start_iteration) * cfg.batch_size
    metrics_out = read_metrics(run_dir) if run_dir is not None and primary else history.arrays()
    state = distributed.to_host(state)  # whole on every process
    if len(evals) > 1:
        log(
            f"first evaluation return {evals[0]['eval/return']:.2f} -> last {evals[-1]['eval/return']:.2f} "
            f"({steps:,} env steps in {wall:.0f}s, {steps / max(wall, 1e-9):,.0f} steps/s; setup+compile {time.perf_counter() - t_setup - wall:.0f}s)"
        )
    return TrainResult(
        cfg,
        state,
        metrics_out,
        _evals_from_metrics(metrics_out),
        run_dir,
        deterministic_policy(trainer, state),
        trainer.networks,
    )


def load(run_dir: str | Path) -> TrainResult:
    """The latest checkpoint of a run directory, as a :class:`TrainResult`."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (config.json is missing)")
    cfg = TrainConfig.load(run_dir / "config.json")
    trainer = make_train(cfg)
    checkpointer = Checkpointer(run_dir / "checkpoints")
    try:
        state = checkpointer.restore(trainer.state_shape)
    finally:
        checkpointer.close()
    metrics = read_metrics(run_dir) if (run_dir / "metrics.csv").exists() else {}
    evals = _evals_from_metrics(metrics) if metrics else {}
    return TrainResult(cfg, state, metrics, evals, run_dir, deterministic_policy(trainer, state), trainer.networks)


__all__ = ["CheckpointError", "Interrupted", "TrainResult", "TrainingDiverged", "load", "read_metrics", "run"]
