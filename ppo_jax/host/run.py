"""One run: ``ppo_jax.train(cfg)`` / ``python -m ppo_jax.train``.

The run's program is the trainer's chunk as it is (K = 1, not vmapped, the env
batch split over ``cfg.num_devices``), compiled ahead of time with its
evaluator; :func:`ppo_jax.host.loop.train` drives it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence

import jax
import numpy as np

from ppo_jax.config import TrainConfig
from ppo_jax.core.evaluator import make_evaluator
from ppo_jax.core.trainer import Trainer, TrainState, make_train, resolve_backend
from ppo_jax.host import distributed, loop
from ppo_jax.host.logs import check_wandb, eval_row
from ppo_jax.host.result import TrainResult
from ppo_jax.host.rundir import open_run_dir, traced_changes

ProgressFn = Callable[[int, Mapping[str, float]], None]


@dataclasses.dataclass(frozen=True)
class OneRun:
    """A :class:`~ppo_jax.host.loop.Program` of one run."""

    trainer: Trainer
    k: int = 1

    @property
    def devices_per_run(self) -> int:
        return len(self.trainer.devices)

    def assemble(self, states: Sequence[TrainState], configs: Sequence[TrainConfig]) -> TrainState:
        (state,), (cfg,) = states, configs
        return self.trainer.place(state.replace(hparams=type(state.hparams).from_config(cfg)))

    def metrics_of(self, metrics: loop.Metrics, i: int) -> loop.Metrics:
        return metrics

    def runs_of(self, state: TrainState) -> list[TrainState]:
        return [state]

    def states_of(self, state: TrainState) -> list[TrainState]:
        return [distributed.to_host(state)]

    def compile(self, state: TrainState, eval_keys: Sequence[jax.Array]) -> loop.Compiled:
        trainer, cfg = self.trainer, self.trainer.config
        t0 = time.perf_counter()
        chunk = trainer.compile_chunk(state)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        play = make_evaluator(
            trainer.env.unwrapped, trainer.networks, cfg.num_eval_envs, cfg.normalize_observations, cfg.episode_length
        )
        (key,) = eval_keys
        compiled = jax.jit(play).lower(state.params["policy"], state.obs_stats, key).compile()

        def evaluate(state: TrainState) -> list[dict[str, float]]:
            nonlocal key
            key, now = jax.random.split(key)
            res = jax.device_get(compiled(state.params["policy"], state.obs_stats, now))
            return [eval_row(res.returns, res.lengths)]

        message = (
            f"{cfg.env} ({cfg.algo}): compiled the training chunk in {compile_s:.1f}s and the evaluator in "
            f"{time.perf_counter() - t0:.1f}s ({cfg.num_envs} envs x {cfg.unroll_length} steps, "
            f"{cfg.iterations_per_chunk} iterations per chunk"
            f"{f', on {len(trainer.devices)} devices' if len(trainer.devices) > 1 else ''}"
            f"{f' of {jax.process_count()} processes' if jax.process_count() > 1 else ''})"
        )
        return loop.Compiled(chunk, evaluate, message)


def run(cfg: TrainConfig, progress_fn: ProgressFn | None = None, *, log: Callable[[str], None] = print) -> TrainResult:
    """Trains ``cfg`` to ``cfg.total_timesteps`` (continuing ``cfg.resume`` if set).

    ``progress_fn(env_steps, metrics)`` is called after every compiled chunk
    with the chunk's last iteration's metrics (``train/``, ``episode/``,
    ``env/`` prefixes) and, when one ran, the evaluation (``eval/``).

    With several processes (``cfg``'s launch settings, or a cluster launcher; see
    :mod:`ppo_jax.host.distributed`) every process calls this: process 0 writes the logs,
    ``log``s and shows the progress bar, every process writes its share of each
    checkpoint and calls ``progress_fn``, and each gets the whole final state.

    Raises :class:`~ppo_jax.host.loop.TrainingDiverged` when a loss or the parameters
    become non-finite, and :class:`~ppo_jax.host.signals.Interrupted` on SIGINT or
    SIGTERM (the run saved where it was).
    """
    check_wandb(cfg)
    distributed.initialize(cfg)
    if not distributed.is_primary():
        log = lambda _: None  # noqa: E731
    cfg = resolve_backend(cfg, log)
    run_dir, saved = open_run_dir(cfg)

    def after_chunk(iteration: int, metrics: list[loop.Metrics], ev: list[dict[str, float]] | None) -> None:
        if progress_fn is not None:
            last = {k: float(np.asarray(v)[-1]) for k, v in metrics[0].items()}
            progress_fn(iteration * cfg.batch_size, {**last, **(ev[0] if ev else {})})

    outcome = loop.train(
        OneRun(make_train(cfg)),
        [loop.Run(cfg, run_dir)],
        resuming=saved is not None,
        changes=traced_changes(saved, cfg) if saved is not None else (),
        after_chunk=after_chunk,
        log=log,
    )
    return outcome.results[0]
