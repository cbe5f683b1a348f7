"""Scoring a trained policy: ``python -m ppo_jax.evaluate RUN_DIR [--episodes 10] [--backend gymnasium|mjx|native] [--seed S] [--video out.mp4]``.

``--backend gymnasium`` (the default) plays the run's deterministic policy,
observation normaliser included, in Gymnasium itself
(``gymnasium.make("HalfCheetah-v5")`` etc., with the file's own solver), so
returns compare with published tables. ``--backend mjx`` and ``--backend native``
play it in our task on that physics backend (whichever the run trained on), as
the training run's evaluations do.

``--video out.mp4`` (or ``.gif``) also renders ``--video-episodes`` episodes
(default 1) of the policy in Gymnasium, headless (:mod:`ppo_jax.tools.video`), and
prints their returns; the scoring is unchanged (``--episodes`` episodes on
``--backend``, printed and written to ``--json`` as without ``--video``). The
rendered episodes use the reset seeds ``--seed, --seed+1, ...``, as the
Gymnasium scoring does, so they are its first episodes, with the same returns.

A run that names a task of one's own by its path (``--env my_tasks.py:MyTask``) is
scored only with ``--trust-task``: the run directory is data, and importing the task
runs its code (docs/TASKS.md).

The scoring itself is :mod:`ppo_jax.tools.scoring`; this module is its command
line, and the API function ``ppo_jax.evaluate(run, ...) -> Score``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import tyro

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from ppo_jax.cli import make_callable, parse_command, plain_warnings
from ppo_jax.host.files import write_atomic
from ppo_jax.tools.scoring import Score, Scorer, evaluate, make_gymnasium_env, play_gymnasium

__all__ = ["EvalArgs", "Score", "Scorer", "evaluate", "main", "make_gymnasium_env", "play_gymnasium"]


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Score a trained run's deterministic policy."""

    run_dir: Annotated[str, tyro.conf.arg(metavar="RUN_DIR")]
    """Run directory made by ppo_jax.train."""
    episodes: int = 10
    """Number of episodes."""
    backend: Scorer = "gymnasium"
    """``gymnasium``: Gymnasium itself (MuJoCo C); ``mjx`` / ``native``: our task on that physics backend."""
    seed: int = 0
    """Seed of the first episode's reset (episode i uses seed + i)."""
    json: str | None = None
    """Also write the report as JSON to this path."""
    video: str | None = None
    """Also render the policy, played in Gymnasium, to this .mp4 (h264) or .gif file (headless: see ppo_jax.tools.video)."""
    video_episodes: int = 1
    """Episodes in the video (reset seeds seed, seed+1, ...)."""
    video_width: int = 640
    """Video frame width in pixels."""
    video_height: int = 480
    """Video frame height in pixels."""
    video_max_steps: int | None = None
    """End each video episode after this many steps (default: at termination or the run's time limit)."""
    trust_task: bool = False
    """Import the task file or module the run names by its path (``dir/file.py:Class``), which runs its
    code; without it such a run is refused (a registered task needs no trust)."""


def _render_video(args: EvalArgs) -> Any:
    """Writes ``--video`` and prints its summary; returns the loaded run, to score it without loading it again."""
    from ppo_jax.config import TrainConfig
    from ppo_jax.host.result import load
    from ppo_jax.tools import gl, video

    gl.gl_backend()  # a MUJOCO_GL that cannot render fails here, before importing mujoco
    video.check_task(TrainConfig.load(Path(args.run_dir) / "config.json").env)  # before the slower load
    run = load(args.run_dir, trust_task=args.trust_task, metrics=False)
    report = video.render(
        run,
        args.video,
        episodes=args.video_episodes,
        width=args.video_width,
        height=args.video_height,
        seed=args.seed,
        max_steps=args.video_max_steps,
    )
    print(report.summary(), flush=True)
    return run


def main(argv: Sequence[str] | None = None) -> int:
    with plain_warnings():  # a skipped damaged checkpoint is one 'warning: ...' line
        return _main(argv)


def _main(argv: Sequence[str] | None) -> int:
    from ppo_jax.host.checkpoint import CheckpointError
    from ppo_jax.tools.gl import VideoError

    args = parse_command(EvalArgs, argv)
    try:
        if not (Path(args.run_dir) / "config.json").exists():
            raise FileNotFoundError(f"{args.run_dir} is not a run directory (config.json is missing)")
        if args.json:
            _check_output(args.json)  # before the scoring, whose report it would lose
        # The video first: a missing OpenGL backend or ffmpeg fails before the scoring runs.
        run = _render_video(args) if args.video else args.run_dir
        report = evaluate(run, args.episodes, args.backend, args.seed, trust_task=args.trust_task)
    except (ValueError, FileNotFoundError, CheckpointError, VideoError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(report.summary())
    if args.json:
        write_atomic(args.json, json.dumps(report.to_dict(), indent=2))
    return 0


def _check_output(path: str) -> None:
    """Raises ``ValueError`` unless ``--json PATH`` can be written: a file (new or not) in a directory."""
    where = Path(path)
    if where.is_dir():
        raise ValueError(f"--json {path} is a directory; give the report's file, e.g. --json {where / 'score.json'}")
    if not where.parent.is_dir():
        raise ValueError(f"--json {path}: there is no directory {where.parent}; create it, or give a path in one")


if __name__ == "__main__":
    sys.exit(main())
else:
    make_callable(__name__, evaluate)
