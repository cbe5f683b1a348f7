"""Training over several processes (hosts) on JAX's own distributed runtime.

:func:`initialize` starts ``jax.distributed`` from a config's
``coordinator_address``, ``num_processes`` and ``process_id``, or, with none of
them given, from what ``jax.distributed.initialize()`` detects of a cluster
launcher (SLURM's ``srun``, Open MPI, Kubernetes). From then on ``jax.devices()``
holds every process's devices; the trainer's mesh spans them
(:func:`ppo_jax.core.trainer.resolve_devices`), so one compiled chunk steps each
process's share of the env batch and its collectives (gradients, statistics,
metrics) run across processes (gloo on CPUs, NCCL on GPUs).

Every process runs the same host loop on the same replicated metrics, so they
take the same decisions; the few that depend on the host (a signal, the clock,
the run directory's name) are agreed on here (:func:`agree`,
:func:`broadcast_str`). Process 0 (:func:`is_primary`) writes the logs and
prints; every process writes its share of each checkpoint (orbax).
"""

from __future__ import annotations

import os
import sys
import threading
import warnings
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from ppo_jax.config import TrainConfig
from ppo_jax.core.program import to_host

#: The config fields of a multi-process launch. They differ between processes (the id)
#: or between launches, so a run directory's ``config.json`` does not keep them.
LAUNCH_FIELDS = ("coordinator_address", "num_processes", "process_id")


def launch_settings(cfg: TrainConfig) -> dict[str, Any]:
    """The launch fields ``cfg`` sets (not ``None``)."""
    return {k: getattr(cfg, k) for k in LAUNCH_FIELDS if getattr(cfg, k) is not None}


def _flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def _flags(settings: dict[str, Any]) -> str:
    return " ".join(f"{_flag(k)} {v}" for k, v in settings.items())


def initialize(cfg: TrainConfig) -> None:
    """Starts ``jax.distributed`` for ``cfg`` (see the module's docstring); nothing for a
    one-process run. Call it before anything else uses JAX.

    A process that cannot join (the coordinator does not answer, or not every process
    came) within ``cfg.distributed_timeout`` seconds prints why and exits with status 2:
    the runtime would otherwise abort the process with a bare ``DEADLINE_EXCEEDED``.
    """
    given = launch_settings(cfg)
    if jax.distributed.is_initialized():
        if cfg.num_processes is not None and cfg.num_processes != jax.process_count():
            raise ValueError(
                f"jax.distributed already runs {jax.process_count()} processes in this Python process, "
                f"not num_processes={cfg.num_processes}; drop --num-processes or restart Python"
            )
        return
    if cfg.num_processes == 1 and cfg.coordinator_address is None:
        return  # one process, said so: no cluster detection either
    if not given:
        _detect_launcher(cfg)
        return
    try:
        with _watchdog(cfg.coordinator_address, cfg.distributed_timeout, cfg.process_id):
            # What is not given, a cluster launcher's variables may give (jax detects them).
            jax.distributed.initialize(
                coordinator_address=cfg.coordinator_address,
                num_processes=cfg.num_processes,
                process_id=cfg.process_id,
                initialization_timeout=_runtime_timeout(cfg),
                heartbeat_timeout_seconds=_heartbeat(cfg),
            )
    except ValueError as err:  # something is missing and no launcher set it
        missing = [k for k in LAUNCH_FIELDS if k not in given]
        if not missing:
            raise ValueError(f"cannot start jax.distributed with {_flags(given)}: {err}") from err
        raise ValueError(
            f"a multi-process run needs --coordinator-address HOST:PORT, --num-processes N and --process-id I "
            f"on every process (got {_flags(given)}; missing {', '.join(map(_flag, missing))}), "
            f"unless a cluster launcher such as SLURM's srun sets the missing ones ({err})"
        ) from err
    except RuntimeError as err:
        raise ValueError(
            f"cannot start jax.distributed ({err}); in Python, call ppo_jax.train with the launch settings "
            "before any other JAX computation, or use the command line"
        ) from err


def _detect_launcher(cfg: TrainConfig) -> None:
    """``jax.distributed.initialize()`` from a cluster launcher's settings, if one launched us."""
    # jax.distributed.initialize() detects SLURM, Open MPI and Kubernetes launches and
    # raises ValueError when there is none; RuntimeError means JAX already runs in this
    # process (a notebook), which a cluster launch does not do before training.
    try:
        with _watchdog(None, cfg.distributed_timeout, None), warnings.catch_warnings():
            # A Kubernetes pod without the kubernetes package warns; one process it is.
            warnings.filterwarnings("ignore", message=".*Kubernetes environment detected.*")
            jax.distributed.initialize(
                initialization_timeout=_runtime_timeout(cfg), heartbeat_timeout_seconds=_heartbeat(cfg)
            )
    except (ValueError, RuntimeError):
        return
    except Exception as err:  # a launcher was detected, but asking it failed
        raise ValueError(
            f"jax.distributed's detection of a cluster launcher failed ({type(err).__name__}: {err}); "
            "pass --num-processes 1 to train in one process, or give --coordinator-address, "
            "--num-processes and --process-id"
        ) from err


def _heartbeat(cfg: TrainConfig) -> int:
    """Seconds without a heartbeat after which the runtime counts a process as lost (JAX's
    default, 100, or ``distributed_timeout`` if shorter): a collective that is not a gloo
    or NCCL call (orbax's barriers while a checkpoint is written) learns only this way
    that the other process is gone."""
    return max(1, min(100, int(cfg.distributed_timeout)))


def _runtime_timeout(cfg: TrainConfig) -> int:
    # The runtime's own deadline comes after the watchdog's, which then speaks first.
    return int(cfg.distributed_timeout) + 30


class _watchdog:
    """Ends the process with a message (exit status 2) if the block runs past ``timeout``
    seconds: ``jax.distributed.initialize`` blocks in C++ until every process joins and
    aborts the process when its deadline passes."""

    def __init__(self, address: str | None, timeout: float, process_id: int | None):
        self.address, self.timeout, self.process_id = address, timeout, process_id
        self._timer: threading.Timer | None = None

    def _fire(self) -> None:
        where = f"the coordinator at {self.address}" if self.address else "the coordinator the cluster launcher named"
        if self.process_id == 0:
            what = (
                f"process 0 runs {where} and not every process joined it within {self.timeout:g} s; "
                "start every process with the same --coordinator-address and --num-processes and its own "
                "--process-id from 0 to N-1 (or raise --distributed-timeout)"
            )
        else:
            who = "this process" if self.process_id is None else f"process {self.process_id}"
            what = (
                f"{who} could not join {where} within {self.timeout:g} s; "
                "is process 0 running, is HOST:PORT its address as the other hosts see it, and is the port "
                "open? (or raise --distributed-timeout)"
            )
        print(f"error: {what}", file=sys.stderr, flush=True)
        os._exit(2)

    def __enter__(self) -> _watchdog:
        self._timer = threading.Timer(self.timeout, self._fire)
        self._timer.daemon = True
        self._timer.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        assert self._timer is not None
        self._timer.cancel()


class ProcessLost(RuntimeError):
    """Another process of a multi-process run stopped (a collective with it failed)."""


def lost_peer(err: BaseException) -> bool:
    """Whether ``err`` is a collective that failed because another process went away (gloo
    and NCCL report it as a runtime error, ``multihost_utils`` re-raises it as ``ValueError``;
    either names the library or the lost connection). Other errors, an out-of-memory one
    say, are not."""
    text = str(err)
    return is_multiprocess() and any(
        k in text for k in ("Gloo", "NCCL", "Connection reset", "Connection closed", "heartbeat")
    )


def is_multiprocess() -> bool:
    return jax.process_count() > 1


def is_primary() -> bool:
    """Whether this is process 0, the one that writes logs and prints."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process got here (nothing with one process)."""
    if is_multiprocess():
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def agree(flags: Sequence[int]) -> np.ndarray:
    """Every process's ``flags`` (small ints), as ``int32[processes, len(flags)]``; with one
    process, ``[flags]`` without a collective."""
    row = np.asarray(flags, np.int32)
    if not is_multiprocess():
        return row[None]
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(row)).reshape(jax.process_count(), -1)


def broadcast_str(text: str, size: int = 1024) -> str:
    """Process 0's ``text`` on every process (at most ``size`` UTF-8 bytes)."""
    if not is_multiprocess():
        return text
    from jax.experimental import multihost_utils

    data = text.encode()
    if len(data) > size:
        raise ValueError(f"{text!r} is longer than {size} bytes")
    buf = np.zeros(size, np.uint8)
    buf[: len(data)] = np.frombuffer(data, np.uint8)
    return bytes(np.asarray(multihost_utils.broadcast_one_to_all(buf))).rstrip(b"\0").decode()


__all__ = ["LAUNCH_FIELDS", "ProcessLost", "agree", "barrier", "broadcast_str", "initialize", "is_primary", "to_host"]
