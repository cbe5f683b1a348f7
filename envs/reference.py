"""Gymnasium's own environments (MuJoCo C), as references for our tasks.

``make_native(name)`` is ``gymnasium.make`` of the task's ``v5`` id, optionally
with the constraint solver of one of our tasks, so that a comparison isolates MJX
(float32, XLA) from MuJoCo (float64, C) running the same algorithm.
``collect_transitions`` records Gymnasium steps: the physics state before each,
the action, and what ``env.step`` returned. An MJX task continues from such a
state with ``task.reset_to(qpos, qvel, qacc_warmstart)``, a native-backend task
with ``task.physics.state_of(data)``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from envs import gymnasium_id
from envs.mujoco import CONES, SOLVERS, MujocoEnv


def make_native(name: str, like: MujocoEnv | None = None, **options: Any) -> Any:
    """``gymnasium.make`` of task ``name``'s Gymnasium id with ``options``.

    With ``like``, the native model's solver, iterations, line-search iterations
    and friction cone are set to that task's; without, the file's own are kept.
    """
    import gymnasium

    env = gymnasium.make(gymnasium_id(name), **options)
    if like is not None:
        opt = env.unwrapped.model.opt
        opt.solver = SOLVERS[like.solver]
        opt.iterations = like.iterations
        opt.ls_iterations = like.ls_iterations
        opt.cone = CONES[like.cone]
    return env


def physics_state(env: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the next native step starts from: ``qpos`` (the Reacher's goal
    included), ``qvel`` and the solver's warm start, ``qacc_warmstart``.

    Raises ``ValueError`` for models with actuator activations, which this
    state leaves out.
    """
    data, model = env.unwrapped.data, env.unwrapped.model
    if model.na:
        raise ValueError(f"the model has {model.na} actuator activations, which physics_state does not record")
    return data.qpos.copy(), data.qvel.copy(), data.qacc_warmstart.copy()


@dataclasses.dataclass
class Transitions:
    """Native steps: the state before each, the action, and what ``env.step`` returned."""

    qpos: np.ndarray  # [N, nq]
    qvel: np.ndarray  # [N, nv]
    qacc_warmstart: np.ndarray  # [N, nv]
    action: np.ndarray  # float32[N, nu]
    obs: np.ndarray  # [N, obs_size]
    reward: np.ndarray  # [N]
    terminated: np.ndarray  # bool[N]
    info: dict[str, np.ndarray]  # the scalar info entries, each [N]
    episode_step: np.ndarray  # [N] steps since the episode's reset
    before: dict[str, np.ndarray]  # the derived fields asked for, as MjData held them before each step


def collect_transitions(env: Any, n: int, stride: int, seed: int, fields: tuple[str, ...] = ()) -> Transitions:
    """Every ``stride``-th step of a seeded uniform-random-action rollout of the
    native ``env``, reset whenever an episode ends, ``n`` of them; with the derived
    ``fields`` (a task's ``fields_before``, e.g. ``xpos``) as ``MjData`` held them before
    each step: computed at the start of the previous step's last substep, not at its
    ``qpos``, so a reward that reads them from the state before a step needs these."""
    env.action_space.seed(seed)
    env.reset(seed=seed)
    rows: list[dict] = []
    t = total = 0
    while len(rows) < n:
        action = env.action_space.sample()
        before = physics_state(env) if total % stride == 0 else None
        derived = {f: getattr(env.unwrapped.data, f).copy() for f in fields} if before is not None else None
        obs, reward, terminated, truncated, info = env.step(action)
        if before is not None:
            scalars = {k: float(v) for k, v in info.items() if np.ndim(v) == 0}
            rows.append(
                dict(state=before, action=action, obs=obs, reward=reward, term=terminated, info=scalars, t=t, f=derived)
            )
        t, total = t + 1, total + 1
        if terminated or truncated:
            env.reset()
            t = 0
    return Transitions(
        qpos=np.stack([r["state"][0] for r in rows]),
        qvel=np.stack([r["state"][1] for r in rows]),
        qacc_warmstart=np.stack([r["state"][2] for r in rows]),
        action=np.stack([r["action"] for r in rows]).astype(np.float32),
        obs=np.stack([r["obs"] for r in rows]),
        reward=np.array([r["reward"] for r in rows]),
        terminated=np.array([r["term"] for r in rows]),
        info={k: np.array([r["info"][k] for r in rows]) for k in rows[0]["info"]},
        episode_step=np.array([r["t"] for r in rows]),
        before={f: np.stack([r["f"][f] for r in rows]) for f in fields},
    )


def replay_step(env: Any, qpos: np.ndarray, qvel: np.ndarray, qacc_warmstart: np.ndarray, action: np.ndarray):
    """One step of native ``env`` from the given state (its derived fields recomputed there):
    ``(obs, reward, terminated, scalar info entries)``."""
    raw = env.unwrapped
    raw.set_state(qpos, qvel)
    raw.data.qacc_warmstart[:] = qacc_warmstart
    obs, reward, terminated, _, info = raw.step(action)
    return obs, reward, terminated, {k: float(v) for k, v in info.items() if np.ndim(v) == 0}
