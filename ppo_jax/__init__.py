"""ppo_jax: PPO for MuJoCo tasks on MJX where one training iteration is one XLA program.

>>> import ppo_jax
>>> cfg = ppo_jax.TrainConfig(env="pointmass", total_timesteps=100_000, output_dir=None)
>>> result = ppo_jax.train(cfg)
>>> action = result.policy(obs)
"""

import os as _os

# XLA:CPU's LAPACK thread pool can deadlock MJX's Newton solver at large
# batches with more than one PJRT thread; one is also faster here.
_os.environ.setdefault("PJRT_NPROC", "1")


def _host_devices() -> int:
    """``PPO_JAX_HOST_DEVICES``, else the cores this process may use."""
    value = _os.environ.get("PPO_JAX_HOST_DEVICES")
    if value:
        return max(1, int(value))
    try:
        return len(_os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return _os.cpu_count() or 1


# XLA:CPU runs one batched MJX step on one core. One host device per core lets
# the trainer split the env batch over the cores (TrainConfig.num_devices).
# This takes effect only if JAX's backends have not started yet; a device count
# already in XLA_FLAGS is kept.
if "xla_force_host_platform_device_count" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (
        _os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_host_devices()}"
    ).strip()

from ppo_jax import gae, losses  # noqa: E402
from ppo_jax.algos.ppo import Hyperparams, Trainer, TrainState, make_train  # noqa: E402
from ppo_jax.checkpoint import CheckpointError  # noqa: E402
from ppo_jax.config import PRESETS, TrainConfig, preset  # noqa: E402
from ppo_jax.runner import TrainingDiverged, TrainResult, load  # noqa: E402
from ppo_jax.runner import run as train  # noqa: E402

__version__ = "0.1.0"


def evaluate(run, episodes: int = 10, backend: str = "gymnasium", seed: int = 0):
    """Scores a run directory or :class:`TrainResult` in Gymnasium, or in our task on the mjx or native backend.

    See :func:`ppo_jax.evaluate.evaluate`; returns an ``EvalReport``.
    """
    import importlib

    return importlib.import_module("ppo_jax.evaluate").evaluate(run, episodes, backend, seed)


__all__ = [
    "PRESETS",
    "CheckpointError",
    "Hyperparams",
    "TrainConfig",
    "TrainResult",
    "TrainState",
    "Trainer",
    "TrainingDiverged",
    "evaluate",
    "gae",
    "load",
    "losses",
    "make_train",
    "preset",
    "train",
]
