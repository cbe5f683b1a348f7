"""ppo_jax: PPO, A2C and TRPO for MuJoCo tasks, where one training iteration is one XLA program.

>>> import ppo_jax
>>> cfg = ppo_jax.preset("pointmass", algo="trpo", output_dir=None)
>>> result = ppo_jax.train(cfg)
>>> action = result.policy(obs)
>>> ppo_jax.evaluate(result, backend="mjx").mean_return

Process-wide settings. Importing ``ppo_jax`` (which every entry point and
script does first) configures the JAX CPU backend of this process, if it has
not started yet, and leaves ``os.environ`` as it found it, so a child process
gets only the settings its own environment asks for:

- ``jax_num_cpu_devices = N`` (JAX's own option), ``N`` the cores this process
  may use, or ``$PPO_JAX_HOST_DEVICES``: XLA:CPU runs one batched MJX step on
  one core, and one host device per core lets the trainer split the env batch
  over the cores (``TrainConfig.num_devices``). A count the environment gives
  JAX itself (``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``, or
  ``JAX_NUM_CPU_DEVICES``) is kept.
- one PJRT CPU thread (``PJRT_NPROC=1``, which XLA reads when the CPU client is
  created): XLA:CPU's LAPACK thread pool can deadlock MJX's Newton solver at
  large batches with more than one, and one is also faster. The variable is set
  only while JAX creates its CPU client and removed again; a ``PJRT_NPROC`` the
  environment sets is used as it is.

Nothing else in the package changes process state at import time; the
command-line entry points also turn on JAX's persistent compilation cache
(``$PPO_JAX_CACHE``, see :func:`ppo_jax.cli.enable_compilation_cache`).
"""

import os as _os

import jax as _jax


def _host_devices() -> int:
    """``PPO_JAX_HOST_DEVICES``, else the cores this process may use."""
    value = _os.environ.get("PPO_JAX_HOST_DEVICES")
    if value:
        return max(1, int(value))
    from envs.base import usable_cores

    return usable_cores()


def _configure_cpu_backend() -> None:
    """The two settings of the module docstring, for a CPU backend that has not started."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        return  # JAX already runs (a notebook that used it first): its settings stand
    explicit = "xla_force_host_platform_device_count" in _os.environ.get("XLA_FLAGS", "")
    if not explicit and "JAX_NUM_CPU_DEVICES" not in _os.environ:
        _jax.config.update("jax_num_cpu_devices", _host_devices())
    factory = xla_bridge._backend_factories.get("cpu")
    if factory is None or "PJRT_NPROC" in _os.environ:
        return

    def make_cpu_client(*args, **kwargs):
        _os.environ["PJRT_NPROC"] = "1"
        try:
            return factory.factory(*args, **kwargs)
        finally:
            _os.environ.pop("PJRT_NPROC", None)

    xla_bridge.register_backend_factory(
        "cpu",
        make_cpu_client,
        priority=factory.priority,
        fail_quietly=factory.fail_quietly,
        experimental=factory.experimental,
        c_api=factory.c_api,
    )


_configure_cpu_backend()


def __getattr__(name: str):
    """The command modules ``ppo_jax.evaluate`` (scoring), ``ppo_jax.export`` (the
    policy as a jax.export artefact), ``ppo_jax.plot``, ``ppo_jax.sweep`` and
    ``ppo_jax.compare``: each is the module of that
    name (for ``python -m ppo_jax.NAME``), callable as its function
    (ppo_jax/cli.py); imported on first use, so that ``python -m`` runs it only once.
    ``ppo_jax.video`` (rendering, which ``evaluate --video`` uses) is imported on first use too."""
    if name in ("evaluate", "export", "plot", "video", "sweep", "compare"):
        import importlib

        return importlib.import_module(f"ppo_jax.{name}")
    raise AttributeError(f"module 'ppo_jax' has no attribute {name!r}")


from ppo_jax import algos  # noqa: E402
from ppo_jax.algos.base import TracedParams  # noqa: E402
from ppo_jax.config import TrainConfig  # noqa: E402
from ppo_jax.core import gae, losses  # noqa: E402
from ppo_jax.core.trainer import Trainer, TrainState, make_train, run_keys  # noqa: E402
from ppo_jax.host.checkpoint import CheckpointError  # noqa: E402
from ppo_jax.host.loop import TrainingDiverged  # noqa: E402
from ppo_jax.host.result import TrainResult, load  # noqa: E402
from ppo_jax.host.run import train_run as train  # noqa: E402
from ppo_jax.presets import PRESETS, preset  # noqa: E402

__version__ = "0.3.0"

__all__ = [
    "PRESETS",
    "CheckpointError",
    "TracedParams",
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
    "run_keys",
    "plot",
    "compare",
    "preset",
    "sweep",
    "train",
    "video",
]
