"""One run: ``ppo_jax.train(cfg)`` / ``python -m ppo_jax.train``: the program of one run
(:func:`ppo_jax.core.program.build`, K = 1), driven by :func:`ppo_jax.host.loop.drive`."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from ppo_jax.config import TrainConfig, check_task
from ppo_jax.core import program
from ppo_jax.core.trainer import resolve_backend
from ppo_jax.host import distributed, loop
from ppo_jax.host.logs import check_wandb
from ppo_jax.host.result import TrainResult
from ppo_jax.host.rundir import open_run_dir, traced_changes

ProgressFn = Callable[[int, Mapping[str, float]], None]


def train_run(
    cfg: TrainConfig, progress_fn: ProgressFn | None = None, *, log: Callable[[str], None] = print
) -> TrainResult:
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
    check_task(cfg)  # the task's class and its options, before a run directory is made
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

    outcome = loop.drive(
        program.build(cfg),
        [loop.Run(cfg, run_dir)],
        resuming=saved is not None,
        changes=traced_changes(saved, cfg) if saved is not None else (),
        after_chunk=after_chunk,
        log=log,
    )
    return outcome.results[0]
