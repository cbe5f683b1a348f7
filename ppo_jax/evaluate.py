"""Scoring a trained policy: ``python -m ppo_jax.evaluate RUN_DIR [--episodes 10] [--backend gymnasium|mjx|native] [--seed S] [--video out.mp4]``.

``--backend gymnasium`` (the default) plays the run's deterministic policy,
observation normaliser included, in Gymnasium itself
(``gymnasium.make("HalfCheetah-v5")`` etc., with the file's own solver), so
returns compare with published tables. ``--backend mjx`` and ``--backend native``
play it in our task on that physics backend (whichever the run trained on), as
the training run's evaluations do.

``--video out.mp4`` (or ``.gif``) also renders ``--video-episodes`` episodes
(default 1) of the policy in Gymnasium, headless (:mod:`ppo_jax.video`), and
prints their returns; the scoring is unchanged (``--episodes`` episodes on
``--backend``, printed and written to ``--json`` as without ``--video``). The
rendered episodes use the reset seeds ``--seed, --seed+1, ...``, as the
Gymnasium scoring does, so they are its first episodes, with the same returns.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before jax starts)
from ppo_jax._modules import make_callable, parse_command

Scorer = Literal["gymnasium", "mjx", "native"]  # where a policy is scored


@dataclasses.dataclass(frozen=True)
class EvalReport:
    """Undiscounted episode returns and lengths of ``episodes`` episodes."""

    env_id: str
    backend: str
    returns: np.ndarray
    lengths: np.ndarray

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns))

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths))

    @property
    def std_length(self) -> float:
        return float(np.std(self.lengths))

    def summary(self) -> str:
        return (
            f"{self.env_id} ({self.backend}), {len(self.returns)} episodes: return {self.mean_return:.2f} "
            f"+- {self.std_return:.2f}, length {self.mean_length:.1f} +- {self.std_length:.1f}"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "env_id": self.env_id,
            "backend": self.backend,
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "mean_length": self.mean_length,
            "std_length": self.std_length,
            "returns": self.returns.tolist(),
            "lengths": self.lengths.tolist(),
        }


def make_gymnasium_env(cfg: Any) -> Any:
    """The native Gymnasium env of a run's task, with the run's task options and time limit."""
    import gymnasium

    import envs

    kwargs = {k: v for k, v in cfg.env_kwargs.items() if k not in envs.PHYSICS_OPTIONS}
    if cfg.episode_length is not None:
        kwargs["max_episode_steps"] = cfg.episode_length
    return gymnasium.make(envs.gymnasium_id(cfg.env), **kwargs)


def play_gymnasium(
    policy: Callable[[np.ndarray], np.ndarray],
    env: Any,
    episodes: int,
    seed: int,
    observe: Callable[[int, int], None] | None = None,
    max_steps: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Runs ``episodes`` episodes (reset seeds ``seed, seed+1, ...``) until termination or
    truncation, or after ``max_steps`` steps. ``observe(episode, step)``, if given, is
    called after each reset (``step`` 0) and after each step (e.g. to render a frame)."""
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, steps, done = 0.0, 0, False
        if observe is not None:
            observe(i, 0)
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(np.asarray(obs, np.float32)).astype(np.float64))
            total += float(reward)
            steps += 1
            done = terminated or truncated or (max_steps is not None and steps >= max_steps)
            if observe is not None:
                observe(i, steps)
        returns.append(total)
        lengths.append(steps)
    return np.array(returns), np.array(lengths)


def evaluate(run: str | Path | Any, episodes: int = 10, backend: Scorer = "gymnasium", seed: int = 0) -> EvalReport:
    """Scores a run (a run directory or a :class:`~ppo_jax.runner.TrainResult`).

    Raises ``ValueError`` for an unknown backend, a non-positive episode count,
    or the Gymnasium backend on a task without a Gymnasium counterpart.
    """
    import jax

    import envs
    from ppo_jax.evaluation import make_evaluator
    from ppo_jax.runner import load

    if backend not in ("gymnasium", *envs.BACKENDS):
        raise ValueError(
            f"backend={backend!r} is unknown; use 'gymnasium' (Gymnasium itself), 'mjx' or 'native' (our task on that physics)"
        )
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1, e.g. 10")
    result = load(run) if isinstance(run, (str, Path)) else run
    cfg = result.config
    if backend == "gymnasium":
        env = make_gymnasium_env(cfg)
        try:
            returns, lengths = play_gymnasium(result.policy, env, episodes, seed)
        finally:
            env.close()
        return EvalReport(envs.gymnasium_id(cfg.env), backend, returns, lengths)
    # The run's physics options hold on the backend it trained on; on the other, the task's defaults.
    kwargs = (
        cfg.env_kwargs
        if backend == cfg.backend
        else {k: v for k, v in cfg.env_kwargs.items() if k not in envs.PHYSICS_OPTIONS}
    )
    task = envs.make(cfg.env, backend=backend, **kwargs)
    evaluator = make_evaluator(task, result.networks, episodes, cfg.normalize_observations, cfg.episode_length)
    res = jax.device_get(
        jax.jit(evaluator)(result.state.params["policy"], result.state.obs_stats, jax.random.PRNGKey(seed))
    )
    return EvalReport(cfg.env, backend, np.asarray(res.returns, np.float64), np.asarray(res.lengths))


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
    """Also render the policy, played in Gymnasium, to this .mp4 (h264) or .gif file (headless: see ppo_jax.video)."""
    video_episodes: int = 1
    """Episodes in the video (reset seeds seed, seed+1, ...)."""
    video_width: int = 640
    """Video frame width in pixels."""
    video_height: int = 480
    """Video frame height in pixels."""
    video_max_steps: int | None = None
    """End each video episode after this many steps (default: at termination or the run's time limit)."""


def _render_video(args: EvalArgs) -> Any:
    """Writes ``--video`` and prints its summary; returns the loaded run, to score it without loading it again."""
    from ppo_jax import video
    from ppo_jax.config import TrainConfig
    from ppo_jax.runner import load

    video.gl_backend()  # a MUJOCO_GL that cannot render fails here, before importing mujoco
    video.check_task(TrainConfig.load(Path(args.run_dir) / "config.json").env)  # before the slower load
    run = load(args.run_dir)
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
    from ppo_jax.checkpoint import CheckpointError
    from ppo_jax.video import VideoError

    args = parse_command(EvalArgs, argv)
    try:
        if not (Path(args.run_dir) / "config.json").exists():
            raise FileNotFoundError(f"{args.run_dir} is not a run directory (config.json is missing)")
        # The video first: a missing OpenGL backend or ffmpeg fails before the scoring runs.
        run = _render_video(args) if args.video else args.run_dir
        report = evaluate(run, args.episodes, args.backend, args.seed)
    except (ValueError, FileNotFoundError, CheckpointError, VideoError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(report.summary())
    if args.json:
        Path(args.json).write_text(json.dumps(report.to_dict(), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
else:
    make_callable(__name__, evaluate)
