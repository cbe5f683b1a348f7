"""Scoring a trained policy: in Gymnasium itself, or in our task on either physics backend.

``backend="gymnasium"`` (the default) plays the run's deterministic policy,
observation normaliser included, in Gymnasium itself
(``gymnasium.make("HalfCheetah-v5")`` etc., with the file's own solver), so
returns compare with published tables. ``backend="mjx"`` and ``"native"``
play it in our task on that physics backend (whichever the run trained on),
with the compiled evaluator of :mod:`ppo_jax.core.evaluator`, as the training
run's evaluations do.

:class:`Score` is what a scoring returns (the episodes' returns and lengths
on the host, with their summary); it is not the compiled evaluator's
:class:`~ppo_jax.core.evaluator.EvalEpisodes`, whose arrays stay on the device.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

Scorer = Literal["gymnasium", "mjx", "native"]  # where a policy is scored


@dataclasses.dataclass(frozen=True)
class Score:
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


def _load_for(run: str | Path, backend: str, trust_task: bool) -> Any:
    """The run directory's latest checkpoint; a task without a Gymnasium twin is refused before
    it is loaded for ``backend="gymnasium"`` (a task's file unimported)."""
    import envs
    from ppo_jax.config import TrainConfig
    from ppo_jax.host.result import load

    if not (Path(run) / "config.json").is_file():
        raise FileNotFoundError(f"{run} is not a run directory (config.json is missing)")
    saved = TrainConfig.load(Path(run) / "config.json")  # imports nothing, trusted or not
    if backend == "gymnasium" and saved.env not in envs.GYMNASIUM_IDS:
        hint = (
            "; its file or module is imported only with --trust-task (or --env the same path)"
            if envs.is_path(saved.env) and not trust_task
            else ""
        )
        raise ValueError(
            f"task {saved.env!r} has no Gymnasium counterpart to score in; score it with --backend mjx or "
            f"--backend native (our task on that physics){hint}"
        )
    return load(run, trust_task=trust_task, metrics=False)


def evaluate(
    run: str | Path | Any, episodes: int = 10, backend: Scorer = "gymnasium", seed: int = 0, *, trust_task: bool = False
) -> Score:
    """Scores a run (a run directory or a :class:`~ppo_jax.host.result.TrainResult`).

    A run directory that names a task of one's own by its path imports it only with
    ``trust_task`` (or where this process trusted the path already, ``envs.trust``):
    importing it runs its code. Raises ``ValueError`` for an unknown backend, a
    non-positive episode count, the Gymnasium backend on a task without a Gymnasium
    counterpart, and (``envs.UntrustedTask``) a task path not trusted.
    """
    import jax

    import envs
    from ppo_jax.core.evaluator import make_evaluator

    if backend not in ("gymnasium", *envs.BACKENDS):
        raise ValueError(
            f"backend={backend!r} is unknown; use 'gymnasium' (Gymnasium itself), 'mjx' or 'native' (our task on that physics)"
        )
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1, e.g. 10")
    if isinstance(run, (str, Path)):
        run = _load_for(run, backend, trust_task)
    result = run
    cfg = result.config
    if backend == "gymnasium":
        env = make_gymnasium_env(cfg)
        try:
            returns, lengths = play_gymnasium(result.policy, env, episodes, seed)
        finally:
            env.close()
        return Score(envs.gymnasium_id(cfg.env), backend, returns, lengths)
    # The run's physics options hold on the backend it trained on; on the other, the task's defaults.
    kwargs = (
        cfg.env_kwargs
        if backend == cfg.backend
        else {k: v for k, v in cfg.env_kwargs.items() if k not in envs.PHYSICS_OPTIONS}
    )
    task = envs.make(cfg.env, backend=backend, **kwargs)
    evaluator = make_evaluator(task, result.networks, episodes, cfg.episode_length)
    res = jax.device_get(
        jax.jit(evaluator)(result.state.policy_params, result.state.obs_stats, jax.random.PRNGKey(seed))
    )
    return Score(cfg.env, backend, np.asarray(res.returns, np.float64), np.asarray(res.lengths))


__all__ = ["Score", "Scorer", "evaluate", "make_gymnasium_env", "play_gymnasium"]
