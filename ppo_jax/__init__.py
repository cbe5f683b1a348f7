"""ppo_jax: PPO, A2C and TRPO for MuJoCo tasks, where one training iteration is one XLA program.

>>> import ppo_jax
>>> cfg = ppo_jax.preset("pointmass", algo="trpo", output_dir=None)
>>> result = ppo_jax.train(cfg)
>>> action = result.policy(obs)
>>> ppo_jax.evaluate(result, backend="mjx").mean_return

Process-wide settings. Importing ``ppo_jax`` (which every entry point and
script does first) changes two environment variables, and only if they are
not set already and JAX's backends have not started:

- ``PJRT_NPROC=1``: XLA:CPU's LAPACK thread pool can deadlock MJX's Newton
  solver at large batches with more than one PJRT thread; one is also faster.
- ``XLA_FLAGS += --xla_force_host_platform_device_count=N``, ``N`` the cores
  this process may use (or ``$PPO_JAX_HOST_DEVICES``): XLA:CPU runs one
  batched MJX step on one core, and one host device per core lets the trainer
  split the env batch over the cores (``TrainConfig.num_devices``). A device
  count already in ``XLA_FLAGS`` is kept.

Nothing else in the package changes process state at import time; the
command-line entry points also turn on JAX's persistent compilation cache
(``$PPO_JAX_CACHE``, see :func:`ppo_jax.train.enable_compilation_cache`).
"""

import os as _os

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


if "xla_force_host_platform_device_count" not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (
        _os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_host_devices()}"
    ).strip()


def __getattr__(name: str):
    """The command modules ``ppo_jax.evaluate`` (scoring), ``ppo_jax.export`` (the
    policy as a jax.export artefact), ``ppo_jax.plot``, ``ppo_jax.sweep`` and
    ``ppo_jax.compare``: each is the module of that
    name (for ``python -m ppo_jax.NAME``), callable as its function
    (ppo_jax/_modules.py); imported on first use, so that ``python -m`` runs it only once.
    ``ppo_jax.video`` (rendering, which ``evaluate --video`` uses) is imported on first use too."""
    if name in ("evaluate", "export", "plot", "video", "sweep", "compare"):
        import importlib

        return importlib.import_module(f"ppo_jax.{name}")
    raise AttributeError(f"module 'ppo_jax' has no attribute {name!r}")


from ppo_jax import algos, gae, losses  # noqa: E402
from ppo_jax.algos.base import Hyperparams  # noqa: E402
from ppo_jax.checkpoint import CheckpointError  # noqa: E402
from ppo_jax.config import PRESETS, TrainConfig, preset  # noqa: E402
from ppo_jax.runner import TrainingDiverged, TrainResult, load  # noqa: E402
from ppo_jax.runner import run as train  # noqa: E402
from ppo_jax.trainer import Trainer, TrainState, make_train  # noqa: E402

__version__ = "0.2.0"

__all__ = [
    "PRESETS",
    "CheckpointError",
    "Hyperparams",
    "TrainConfig",
    "TrainResult",
    "TrainState",
    "Trainer",
    "TrainingDiverged",
    "algos",
    "evaluate",
    "export",
    "gae",
    "load",
    "losses",
    "make_train",
    "plot",
    "compare",
    "preset",
    "sweep",
    "train",
    "video",
]
