"""What a run produced (:class:`TrainResult`), and reading one back from its directory."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ppo_jax.config import TrainConfig
from ppo_jax.core.networks import Networks
from ppo_jax.core.trainer import Trainer, TrainState, make_train, run_keys
from ppo_jax.host.checkpoint import Checkpointer
from ppo_jax.host.logs import evals_from_metrics, read_metrics


@dataclasses.dataclass
class TrainResult:
    """What a run produced.

    Attributes:
      config: the run's configuration.
      state: the final :class:`~ppo_jax.core.trainer.TrainState`.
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
    apply = jax.jit(trainer.networks.act)
    params, stats = state.policy_params, state.obs_stats

    def policy(obs: Any) -> np.ndarray:
        return np.asarray(apply(params, stats, jnp.asarray(obs, jnp.float32)))

    return policy


def result(
    cfg: TrainConfig, trainer: Trainer, state: TrainState, metrics: dict[str, np.ndarray], run_dir: Path | None
) -> TrainResult:
    """The :class:`TrainResult` of one run's final (host) ``state`` and ``metrics``."""
    evals = evals_from_metrics(metrics)  # empty arrays without evaluations
    return TrainResult(cfg, state, metrics, evals, run_dir, deterministic_policy(trainer, state), trainer.networks)


def load(run_dir: str | Path, *, trust_task: bool = False, metrics: bool = True) -> TrainResult:
    """The latest readable checkpoint of a run directory, as a :class:`TrainResult`. A task the
    run names by its path is imported only with ``trust_task`` (or once trusted, ``envs.trust``).

    Reading creates and changes nothing in ``run_dir``. ``metrics=False`` leaves ``metrics.csv``
    unread (``metrics`` and ``evals`` empty): scoring and exporting need the checkpoint alone.
    A newer checkpoint that cannot be read is skipped for the older one with a
    :class:`~ppo_jax.host.checkpoint.CheckpointWarning`; leaves an older checkpoint lacks (fields
    added to the train state since) are the run's fresh initial state's, with a warning too.
    Raises ``FileNotFoundError`` without ``config.json`` and
    :class:`~ppo_jax.host.checkpoint.CheckpointError` without a readable, fitting checkpoint.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise FileNotFoundError(f"{run_dir} is not a run directory (config.json is missing)")
    cfg = TrainConfig.load(run_dir / "config.json", trust_task=trust_task)
    trainer = make_train(cfg)
    checkpointer = Checkpointer(run_dir / "checkpoints", read_only=True)
    try:
        state = checkpointer.restore(trainer.state_shape, fill=lambda: jax.jit(trainer.init)(run_keys(cfg.seed)[0]))
    finally:
        checkpointer.close()
    rows = read_metrics(run_dir) if metrics and (run_dir / "metrics.csv").exists() else {}
    return result(cfg, trainer, state, rows, run_dir)
