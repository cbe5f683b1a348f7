"""Exporting a run's policy (``python -m ppo_jax.export RUN_DIR [--output PATH] [--platforms cpu cuda] [--overwrite]``).

Writes the run's deterministic policy -- the observation normaliser, the
policy network's mean and the mapping into the action box, with every
parameter baked in as a constant -- as a serialized :mod:`jax.export`
artefact (StableHLO, default ``RUN_DIR/policy.jax``), and its description as
JSON next to it (``PATH.json``: task, Gymnasium id, sizes, action box,
algorithm, env steps trained, platforms, jax version, how to load it).

The artefact maps ``float32[N, obs_size]`` to ``float32[N, action_size]`` for
any batch size ``N >= 1`` (a symbolic dimension); a single observation is
``obs[None]`` (its action ``[0]``). It is lowered for CPU and CUDA GPUs by
default (``platforms``, ``--platforms``); the caller's default device picks which one runs.

Loading it needs jax alone (and the ``flatbuffers`` package jax's
deserializer uses), not ppo_jax, flax or the tasks::

    import jax, numpy as np
    policy = jax.export.deserialize(bytearray(open("policy.jax", "rb").read()))
    actions = policy.call(np.zeros((5, obs_size), np.float32))  # [5, action_size]

:func:`load_policy` does the same and also takes a single ``[obs_size]`` observation.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

import ppo_jax
from ppo_jax.host.files import write_atomic

#: The artefact's file name in the run directory when no path is given.
DEFAULT_NAME = "policy.jax"
#: Platforms the artefact is lowered for (lowering needs no such device here).
DEFAULT_PLATFORMS = ("cpu", "cuda")
#: The platforms jax.export lowers for (it does not check the names itself).
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")


def metadata_path(path: str | Path) -> Path:
    """Where the description of the artefact at ``path`` lives: ``PATH.json``."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def _prepare_output(path: Path, overwrite: bool = False) -> None:
    """Refuses an output path that cannot be written, or (without ``overwrite``) whose artefact
    or description exists already (before any work is done)."""
    if path.is_dir():
        raise OSError(
            f"cannot write the policy to {path}: it is a directory; pass a file path, e.g. {path / DEFAULT_NAME}"
        )
    if not overwrite:
        for existing in (path, metadata_path(path)):
            if existing.exists() or existing.is_symlink():
                raise FileExistsError(f"{existing} exists; pass --overwrite to replace it, or --output another path")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(f"cannot write the policy to {path}: {err.strerror or err}") from err


def _write(path: Path, data: bytes | str) -> None:
    """Writes ``data`` atomically: a reader sees the previous file or the new one, whole."""
    try:
        write_atomic(path, data)
    except OSError as err:
        raise OSError(f"cannot write {path}: {err.strerror or err}") from err


def check_platforms(platforms: Sequence[str]) -> None:
    """Raises ``ValueError`` unless ``platforms`` is one or more of :data:`PLATFORMS`."""
    if isinstance(platforms, str) or not platforms or any(p not in PLATFORMS for p in platforms):
        raise ValueError(f"platforms={platforms!r}: choose one or more of {', '.join(PLATFORMS)}")


def policy_function(result: Any) -> Callable[[Any], Any]:
    """``fn(obs[N, obs_size]) -> action[N, action_size]`` with the run's final
    parameters and normaliser closed over as host constants."""
    import jax

    params, stats = jax.device_get((result.state.policy_params, result.state.obs_stats))
    return lambda obs: result.networks.act(params, stats, obs)


def export_policy(result: Any, platforms: Sequence[str] = DEFAULT_PLATFORMS) -> tuple[Any, dict[str, Any]]:
    """``(jax.export.Exported, metadata)`` of a :class:`~ppo_jax.host.result.TrainResult`'s deterministic policy.

    Raises ``ValueError`` for a platform not in :data:`PLATFORMS` or one that jax cannot lower for.
    """
    import jax
    import jax.numpy as jnp

    import envs

    check_platforms(platforms)
    cfg = result.config
    box = result.networks.box
    obs_size, action_size = int(np.shape(result.state.obs_stats.mean)[-1]), int(np.shape(box.low)[-1])
    spec = jax.ShapeDtypeStruct(jax.export.symbolic_shape(f"N, {obs_size}"), jnp.float32)
    try:
        exported = jax.export.export(jax.jit(policy_function(result)), platforms=tuple(platforms))(spec)
    except (ValueError, NotImplementedError) as err:
        raise ValueError(f"cannot export for platforms {tuple(platforms)}: {err}") from err
    meta = {
        "format": "jax.export",
        "task": cfg.env,
        "gymnasium_id": envs.GYMNASIUM_IDS.get(cfg.env),
        "obs_size": obs_size,
        "action_size": action_size,
        "action_low": np.asarray(box.low, np.float32).tolist(),
        "action_high": np.asarray(box.high, np.float32).tolist(),
        "input": {"shape": ["N", obs_size], "dtype": "float32"},
        "output": {"shape": ["N", action_size], "dtype": "float32"},
        "platforms": list(exported.platforms),
        "algorithm": cfg.algo,
        "env_steps": int(result.env_steps),
        "normalize_observations": bool(cfg.normalize_observations),
        "squash": bool(cfg.squash),
        "jax_version": jax.__version__,
        "calling_convention_version": int(exported.calling_convention_version),
        "ppo_jax_version": ppo_jax.__version__,
    }
    return exported, meta


def load_snippet(file_name: str, obs_size: int) -> list[str]:
    """The three lines that load the artefact ``file_name`` with jax alone and call it."""
    return [
        "import jax, numpy as np",
        f'policy = jax.export.deserialize(bytearray(open("{file_name}", "rb").read()))',
        f"actions = policy.call(np.zeros((1, {obs_size}), np.float32))",
    ]


def _serialize(exported: Any) -> bytes:
    try:
        return bytes(exported.serialize())
    except ImportError as err:  # jax's serializer imports flatbuffers on first use
        raise ImportError(f"exporting needs the flatbuffers package (pip install flatbuffers): {err}") from err


def export(
    run: str | Path | Any,
    path: str | Path | None = None,
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
    *,
    overwrite: bool = False,
) -> Path:
    """Writes a run's (a run directory's or a :class:`~ppo_jax.host.result.TrainResult`'s)
    deterministic policy to ``path`` (default ``RUN_DIR/policy.jax``) and its
    metadata to ``PATH.json``, each atomically; returns ``path``. An existing ``path`` or
    ``PATH.json`` is replaced only with ``overwrite``. Reading a run directory creates nothing
    in it but the two files (its ``metrics.csv`` is not read).

    Raises ``FileNotFoundError`` for a missing run directory,
    :class:`~ppo_jax.host.checkpoint.CheckpointError` for a missing or unreadable checkpoint,
    ``FileExistsError`` for an existing output without ``overwrite``,
    ``OSError`` for an output path that cannot be written, and ``ValueError``
    for an unknown platform or a result without a run directory and no ``path``.
    """
    from ppo_jax.host.result import load

    if path is None:
        run_dir = Path(run) if isinstance(run, (str, Path)) else run.run_dir
        if run_dir is None:
            raise ValueError("this run has no run directory; pass the output path, e.g. export(result, 'policy.jax')")
        path = Path(run_dir) / DEFAULT_NAME
    path = Path(path)
    if isinstance(run, (str, Path)) and not (Path(run) / "config.json").exists():
        raise FileNotFoundError(f"{run} is not a run directory (config.json is missing)")
    check_platforms(platforms)
    _prepare_output(path, overwrite)
    result = load(run, metrics=False) if isinstance(run, (str, Path)) else run
    exported, meta = export_policy(result, platforms)
    _write(path, _serialize(exported))
    meta["file"] = path.name
    meta["load"] = load_snippet(path.name, meta["obs_size"])
    _write(metadata_path(path), json.dumps(meta, indent=2) + "\n")
    return path


def load_policy(path: str | Path) -> Callable[[Any], np.ndarray]:
    """``policy(obs) -> action`` from an exported artefact, with jax alone.

    ``obs`` is ``[N, obs_size]`` or a single ``[obs_size]`` observation (cast to float32).
    """
    import jax

    exported = jax.export.deserialize(bytearray(Path(path).read_bytes()))
    call = jax.jit(exported.call)

    def policy(obs: Any) -> np.ndarray:
        x = np.asarray(obs, np.float32)
        return np.asarray(call(x[None]))[0] if x.ndim == 1 else np.asarray(call(x))

    return policy


__all__ = [
    "DEFAULT_NAME",
    "DEFAULT_PLATFORMS",
    "PLATFORMS",
    "check_platforms",
    "export",
    "export_policy",
    "load_policy",
    "load_snippet",
    "metadata_path",
    "policy_function",
]
