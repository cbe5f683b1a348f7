"""Exporting a run's policy: ``python -m ppo_jax.export RUN_DIR [--output PATH] [--platforms cpu cuda] [--overwrite]``.

Writes the run's deterministic policy, every parameter baked in, as a
serialized :mod:`jax.export` artefact (default ``RUN_DIR/policy.jax``) that
maps ``float32[N, obs_size]`` to ``float32[N, action_size]`` and loads with jax
alone, and its description as JSON next to it (``PATH.json``). The export
itself is :mod:`ppo_jax.tools.export` (the artefact and how to load it); this
module is its command line, and the API function
``ppo_jax.export(run, path=None, platforms=("cpu", "cuda"), *, overwrite=False) -> Path``
(``ppo_jax.export.load_policy(path) -> policy(obs)``). A run that names a task of
one's own by its path is exported only with ``--trust-task`` (importing the task runs
its code; docs/TASKS.md).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import tyro

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from ppo_jax.cli import make_callable, parse_command, plain_warnings
from ppo_jax.config import TrainConfig
from ppo_jax.tools.export import (
    DEFAULT_NAME,
    DEFAULT_PLATFORMS,
    PLATFORMS,
    check_platforms,
    export,
    export_policy,
    load_policy,
    load_snippet,
    metadata_path,
    policy_function,
)

__all__ = [
    "DEFAULT_NAME",
    "DEFAULT_PLATFORMS",
    "PLATFORMS",
    "ExportArgs",
    "check_platforms",
    "export",
    "export_policy",
    "load_policy",
    "load_snippet",
    "main",
    "metadata_path",
    "policy_function",
]


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    """Export a trained run's deterministic policy as a jax.export artefact."""

    run_dir: Annotated[str, tyro.conf.arg(metavar="RUN_DIR")]
    """Run directory made by ppo_jax.train."""
    output: str | None = None
    """Where to write the artefact (default RUN_DIR/policy.jax); its metadata goes to OUTPUT.json."""
    overwrite: bool = False
    """Replace an existing artefact (and its OUTPUT.json); without it an existing one is refused."""
    platforms: tuple[str, ...] = DEFAULT_PLATFORMS
    """Platforms to lower for (any of cpu, cuda, rocm, tpu); the loader's default device picks one."""
    trust_task: bool = False
    """Import the task file or module the run names by its path (``dir/file.py:Class``), which runs its
    code; without it such a run is refused (a registered task needs no trust)."""


def main(argv: Sequence[str] | None = None) -> int:
    with plain_warnings():  # a skipped damaged checkpoint is one 'warning: ...' line
        return _main(argv)


def _main(argv: Sequence[str] | None) -> int:
    from ppo_jax.host.checkpoint import CheckpointError

    args = parse_command(ExportArgs, argv)
    try:
        if args.trust_task and (Path(args.run_dir) / "config.json").is_file():
            TrainConfig.load(Path(args.run_dir) / "config.json", trust_task=True)  # envs.trust of its task
        path = export(args.run_dir, args.output, args.platforms, overwrite=args.overwrite)
    except (ValueError, OSError, ImportError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path} ({path.stat().st_size:,} bytes; {', '.join(args.platforms)}) and {metadata_path(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
else:
    make_callable(__name__, export)
