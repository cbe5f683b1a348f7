"""Fidelity: every MJX task against native Gymnasium ``v5`` (MuJoCo's C engine).

The native data is made here, in well under a second of native MuJoCo per task: seeded
random-action rollouts of ``gymnasium.make("<Task>-v5")``, reset whenever an episode ends.
The MJX side uses the session's compiled batched programs (``compiled_task`` in conftest), the
same ones the env contract test uses, so nothing here compiles again.

Solver settings. The native model's solver, iterations and line-search iterations are set to
the MJX task's (Newton; 4 / 8 iterations / line-search iterations by default, 2 / 4 for the
Reacher, 10 / 20 for HumanoidStandup), so the differences measured are MJX (float32, XLA)
against MuJoCo C (float64) running the same algorithm. This matters most for the humanoids:
their MJCF files ask for PGS (50 iterations), which MJX does not implement; against PGS the
contact forces, hence ``cfrc_ext`` and the contact / impact cost, would differ by whatever PGS
and Newton disagree on. The solver's warm start (``qacc_warmstart``, the previous step's
accelerations) is part of what the next step starts from, so it is recorded with ``qpos`` and
``qvel`` and given to MJX too.

Tolerances. Every comparison is entry by entry, ``|mjx - native| <= tol * (1 + |native|)``
(``tol`` is both the absolute and the relative tolerance), and a failure names the worst
entry. Each ``tol`` is a little above the worst error measured on this 2-core CPU with the
seeds below (the measured worst is in the comment next to it); ``1e-6`` is the floor, about
8 float32 epsilons. Where they differ, the errors come from:

- float32: MJX computes in float32 from the float64 native state rounded to float32; alone
  that gives errors of 1e-7 to 1e-6 (the Reacher, the Hopper).
- the solver: with at most 4 Newton iterations the contact forces have not converged, and
  float32 against float64 changes both the iterates and where the tolerance test stops them:
  up to ~1e-4 on velocities (the HalfCheetah, the humanoids) and ~1e-3 on the humanoids'
  ``cfrc_ext``, which is these contact forces themselves.
- discontinuities: where a contact switches on within a step (the floor's ``margin`` is
  crossed in one of the RK4 stages), the step is discontinuous in the state. Native itself,
  stepped from the same state perturbed by 1e-6, changes by up to 0.3 on ``qvel`` at such
  samples. HumanoidStandup (lying on the floor with many contacts) has a few such samples,
  where all its velocity-dependent entries differ by up to ~0.1: its one-step test allows
  ``ONE_STEP_OUTLIERS`` of them, compared with ``ONE_STEP_OUTLIER_TOL``. HalfCheetah's draw
  has none with the pinned MuJoCo (constraints.txt), but a release that rounds its last bits
  otherwise draws other states (the rollout is chaotic): it may have one or two, below 1e-3.
- chaos: over 50 steps the HalfCheetah's flips and bounces amplify any difference (native
  against itself from a state perturbed by 1e-6 differs by up to 2.65 (1 + |R|) in the 50-step
  return R), so its per-episode 50-step return is only a sanity bound; its first 10 steps and
  its mean return over the batch are compared tightly. The Ant's bounces do so within 10 steps:
  its outliers are counted against native's own, measured in the test (``SPREAD_EPS``).

``scripts/fidelity_spread.py`` measures native against itself on this module's draws.
"""

from __future__ import annotations

import gymnasium
import jax
import numpy as np
import pytest
from conftest import REPO, tiered

import envs
from envs.reference import collect_transitions, make_native, physics_state, replay_step

TASKS = list(envs.GYMNASIUM_IDS)
#: The default tier checks HalfCheetah (conftest.DEFAULT_TASK); every task runs with -m slow.
TIERED_TASKS = tiered(TASKS)
#: MJX's kinematics of Pusher's model takes ~80 ms per call on this 2-core CPU (Hopper's 0.7 ms;
#: docs/TASKS.md), so one MJX env step costs seconds: Pusher's one-step test takes one batch of
#: its samples, and it has no open-loop test (50 steps of a batch would take minutes).
ONE_STEP_SAMPLES_OF = {"pusher": 16}
OPEN_LOOP_TASKS = tiered([t for t in TASKS if t != "pusher"])

#: One-step samples per task, stepped in chunks of the task's batch size.
ONE_STEP_SAMPLES = 256
#: One sample every STRIDE native steps, so the samples spread over episode times: the
#: 1000-step tasks' samples span a whole episode, the Reacher's 15 episodes of 50 steps; the
#: Hopper and the Humanoid fall within a few dozen random-action steps, so theirs span many
#: episodes (their terminating steps included).
STRIDE = {
    "halfcheetah": 4,
    "hopper": 3,
    "walker2d": 3,
    "ant": 4,
    "swimmer": 4,
    "reacher": 3,
    "pusher": 3,
    "inverted_pendulum": 1,
    "inverted_double_pendulum": 1,
    "humanoid": 3,
    "humanoidstandup": 4,
}
SEED = 0
OPEN_LOOP_STEPS = 50
OPEN_LOOP_SEED = 1000  # native reset seeds OPEN_LOOP_SEED + i for the i-th of the batch

#: The parts of the humanoids' 348-dim observation, in order (Gymnasium v5 defaults).
HUMANOID_OBS_PARTS = {"qpos": 22, "qvel": 23, "cinert": 130, "cvel": 78, "qfrc_actuator": 17, "cfrc_ext": 78}

#: One-step tolerances: the observation (the humanoids' by part), the reward, each reward
#: term, and ``info``: the other scalar info entries (positions, velocities), all at once.
#: Measured worst in the comments (256 samples each).
ONE_STEP_TOL: dict[str, dict[str, float]] = {
    "halfcheetah": {
        "obs": 3e-4,  # 1.6e-4, qvel; the solver (1e-6 perturbations move native by 2.8e-3 there)
        "reward": 3e-5,  # 1.7e-5
        "reward_forward": 3e-5,  # 1.3e-5
        "reward_ctrl": 1e-6,  # 0: a function of the action only
        "info": 3e-5,  # 1.3e-5, x_velocity
    },
    "hopper": {
        "obs": 1e-5,  # 4.6e-6
        "reward": 2e-6,  # 9.3e-7
        "reward_forward": 3e-6,  # 1.4e-6
        "reward_ctrl": 1e-6,  # 2.3e-10
        "reward_survive": 1e-6,  # 0
        "info": 3e-6,  # 1.4e-6, x_velocity
    },
    "reacher": {
        "obs": 2e-6,  # 8.4e-7
        "reward": 1e-6,  # 9.3e-8
        "reward_dist": 1e-6,  # 1.3e-7
        "reward_ctrl": 1e-6,  # 5.7e-8
        "info": 1e-6,  # no other scalar entries
    },
    "walker2d": {
        "obs": 1e-4,  # 5.9e-5, qvel
        "reward": 1e-5,  # 6.5e-6
        "reward_forward": 6e-6,  # 3.5e-6
        "reward_ctrl": 1e-6,  # 0: a function of the action only
        "reward_survive": 1e-6,  # 0
        "info": 6e-6,  # 3.5e-6, x_velocity
    },
    # With elliptic cones on both engines (conftest.MJX_OPTIONS) and Newton 10 / 20: all samples
    # but as many as native has against itself (SPREAD_EPS; a foot's contact switching within the step).
    "ant": {
        "obs": 2e-3,  # 1.6e-3 outside the outliers (median 2.5e-5); native from 1e-6 perturbations: 1.6e-4
        "reward": 1e-4,  # 3.9e-5 outside the outliers; native: 2.4e-5
        "reward_forward": 1e-4,  # 4.1e-5 outside the outliers; native: 2.5e-5
        "reward_ctrl": 1e-6,  # 1.1e-7: a function of the action only
        "reward_contact": 1e-4,  # 4.9e-5, from cfrc_ext
        "reward_survive": 1e-6,  # 0
        "info": 1e-4,  # positions and velocities; native: 2.5e-5
    },
    "swimmer": {
        "obs": 6e-6,  # 3.5e-6
        "reward": 4e-6,  # 2.3e-6
        "reward_forward": 4e-6,  # 2.3e-6
        "reward_ctrl": 1e-6,  # 1.5e-11
        "info": 6e-6,  # 3.8e-6, y_velocity
    },
    "pusher": {
        "obs": 3e-5,  # 1.7e-5, qvel
        "reward": 1e-6,  # 1.0e-7
        "reward_dist": 1e-6,  # 2.3e-8
        "reward_ctrl": 1e-6,  # 9.4e-8
        "reward_near": 1e-6,  # 6.4e-8
        "info": 1e-6,  # no other scalar entries
    },
    "inverted_pendulum": {
        "obs": 1e-6,  # 2.1e-7
        "reward": 1e-6,  # 0: 1 until the step that terminates
        "reward_survive": 1e-6,  # 0
        "info": 1e-6,  # no other scalar entries
    },
    "inverted_double_pendulum": {
        "obs": 2e-6,  # 9.2e-7
        "reward": 1e-6,  # 1.8e-7
        "reward_survive": 1e-6,  # 0
        "info": 1e-6,  # 2.4e-7, distance_penalty
    },
    "humanoid": {
        "obs/qpos": 1e-5,  # 5.4e-6
        "obs/qvel": 5e-4,  # 2.8e-4
        "obs/cinert": 6e-5,  # 3.6e-5
        "obs/cvel": 2e-4,  # 8.7e-5
        "obs/qfrc_actuator": 1e-6,  # 5.7e-8: gear * ctrl
        "obs/cfrc_ext": 3e-3,  # 1.7e-3: the unconverged contact forces
        "reward": 4e-4,  # 1.8e-4, from reward_contact and reward_forward
        # 1.4e-4; 1.4e-3 while MJX started from xipos at the state's qpos instead of Gymnasium's
        # (from the previous step's last substep: ``collect_transitions(fields=...)``)
        "reward_forward": 3e-4,
        "reward_ctrl": 1e-6,  # 2.1e-8
        "reward_contact": 2e-4,  # 1.2e-4, from cfrc_ext
        "reward_survive": 1e-6,  # 0
        "info": 5e-4,  # 2.6e-4, y_velocity
    },
    # All samples but ONE_STEP_OUTLIERS. The worst values in the comments were measured with
    # Newton 4 / 8; with the default 10 / 20 the same tolerances hold for all but 5 samples
    # (34, 36, 50, 85, 221: contacts switching, see ONE_STEP_OUTLIER_TOL).
    "humanoidstandup": {
        "obs/qpos": 1e-5,  # 3.4e-6
        "obs/qvel": 2e-4,  # 1.2e-4
        "obs/cinert": 3e-5,  # 1.5e-5
        "obs/cvel": 1.5e-4,  # 6.4e-5
        "obs/qfrc_actuator": 1e-6,  # 5.7e-8: gear * ctrl
        "obs/cfrc_ext": 4e-3,  # 2.4e-3: the unconverged contact forces
        "reward": 2e-6,  # 7.6e-7
        "reward_linup": 2e-6,  # 5.3e-7
        "reward_quadctrl": 1e-6,  # 2e-8
        "reward_impact": 4e-5,  # 2.3e-5, from cfrc_ext
        "info": 2e-5,  # 9.0e-6, z_distance_from_origin at sample 107 (positions)
    },
}
#: Samples that may exceed ``ONE_STEP_TOL`` (a contact switching on within the step; see the
#: module docstring), counted over all the compared quantities, and the tolerance that holds
#: for them; quantities at ``FLOOR`` get none.
ONE_STEP_OUTLIERS = {"humanoidstandup": 6}
#: HalfCheetah: mujoco 4.0.1's draw of states (constraints.txt) has none over its tolerances, and
#: the test allows none there; mujoco 4.1.0 rounds its last bits otherwise, so the chaotic native
#: rollout draws other states, one of them a contact where 1e-6 perturbations move native by
#: 2.9e-3: obs 3.4e-4 there (MJX 3.17.0 and 4.1.0 give the same bits); over seeds 0-6 of both
#: releases, at most one sample a quantity over, the worst 4.7e-4 (obs) and 1.4e-4 (reward):
#: two samples are allowed with any other mujoco.
UNPINNED_OUTLIERS = {"halfcheetah": 2}
#: HumanoidStandup: at Newton 10 / 20 (the default) the worst are 0.0315 (cvel), 0.0203
#: (cfrc_ext), 0.0186 (qvel); at 4 / 8 they were 0.119 (cfrc_ext), 0.114 (cvel), 0.080 (qvel).
#: Ant (elliptic cones on both, Newton 10 / 20): 20 samples over its tolerances (a foot's contact
#: switching on within the step), the worst 0.045 (obs), 0.025 (reward); with the file's pyramidal
#: cones, 1.39 and 0.16 (conftest.MJX_OPTIONS). Its outliers are counted against native's own
#: (``SPREAD_EPS``): from states perturbed by 2.5e-5, native has 30-40 samples over the same
#: tolerances, the worst 0.09 (obs), 0.029 (reward).
ONE_STEP_OUTLIER_TOL = {"halfcheetah": 1e-3, "humanoidstandup": 0.05}


def sample_errors(ours, ref) -> np.ndarray:
    """``|ours - ref| / (1 + |ref|)`` entry by entry (``inf`` where ``ours`` is not finite)."""
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, (ours.shape, ref.shape)
    return np.where(np.isfinite(ours), np.abs(ours - ref) / (1.0 + np.abs(ref)), np.inf)


def count_over(checks) -> int:
    """The samples over a tolerance in ``checks`` (as :func:`check_samples` takes them), each counted once."""
    over = [sample_errors(a, b).reshape(len(b), -1).max(1) > tol for a, b, tol in checks.values()]
    return int(np.logical_or.reduce(over).sum())


def native_one_step_spread(name: str, env, native, eps: float, checks) -> tuple[int, float]:
    """Native against itself, one step from each of ``native``'s states as recorded and perturbed
    by uniform noise of ``eps`` on ``qpos`` and ``qvel``, compared as ``checks`` compares MJX:
    the samples over a tolerance, and the worst error."""
    rng = np.random.default_rng(SEED)
    pairs = []
    for i in range(len(native.action)):
        q, v, w, a = native.qpos[i], native.qvel[i], native.qacc_warmstart[i], native.action[i]
        moved = replay_step(env, q + rng.uniform(-eps, eps, q.shape), v + rng.uniform(-eps, eps, v.shape), w, a)
        pairs.append((moved, replay_step(env, q, v, w, a)))
    values = {}
    for side in (0, 1):
        obs = np.stack([p[side][0] for p in pairs])
        values[side] = {**obs_parts(name, obs), "reward": np.array([p[side][1] for p in pairs])}
        for k in pairs[0][side][3]:
            values[side][k if k.startswith("reward_") else f"info {k}"] = np.array([p[side][3][k] for p in pairs])
    own = {k: (values[0][k], values[1][k], tol) for k, (_, _, tol) in checks.items()}
    worst = max(float(sample_errors(a, b).max()) for a, b, _ in own.values())
    return count_over(own), worst


def one_step_outliers(name: str) -> int:
    """The samples of task ``name`` allowed over ``ONE_STEP_TOL`` with the installed mujoco."""
    import mujoco

    pins = (REPO / "constraints.txt").read_text().splitlines()
    pinned = f"mujoco=={mujoco.__version__}" in pins  # the release the tolerances are measured with
    return ONE_STEP_OUTLIERS.get(name, 0) + (0 if pinned else UNPINNED_OUTLIERS.get(name, 0))


#: Open-loop tolerances, on batch-size episodes from native reset states: the reset
#: observation, the return of the first 10 steps and of the first 50 (both up to a
#: termination), and the mean 50-step return over the batch. Measured worst in the comments.
OPEN_LOOP_TOL: dict[str, dict[str, float]] = {
    "halfcheetah": {
        "reset_obs": 1e-6,  # 1.1e-8
        "return_10": 3e-3,  # 1.0e-3; native against itself from 1e-6 perturbations: 2.5e-3
        "return_50": 3.0,  # 0.55 (5.5 on -9.0): chaos; native against itself from 1e-6 perturbations: 2.65
        "mean_return_50": 0.03,  # 1.8e-3; native against itself: 0.010-0.011
    },
    "hopper": {
        "reset_obs": 1e-6,  # 2.6e-8
        "return_10": 3e-6,  # 7.8e-7
        "return_50": 5e-6,  # 1.3e-6
        "mean_return_50": 1e-6,  # 9e-9
    },
    "reacher": {
        "reset_obs": 1e-6,  # 3.2e-8
        "return_10": 1e-6,  # 1.3e-7
        "return_50": 2e-5,  # 5.5e-6
        "mean_return_50": 1e-6,  # 4e-8
    },
    "walker2d": {
        "reset_obs": 1e-6,  # 2.7e-8
        "return_10": 5e-5,  # 2.4e-5
        "return_50": 8e-5,  # 3.9e-5
        "mean_return_50": 1e-5,  # 4.1e-6
    },
    # All episodes but as many as native has against itself (SPREAD_EPS, see there).
    "ant": {
        "reset_obs": 1e-6,  # 2.9e-8
        "return_10": 1e-3,  # 10 of 64 episodes over it, counted as outliers (SPREAD_EPS)
        "return_50": 1.5,  # 8 of 64 over it (outliers); native against itself from 1e-6 perturbations: 19.8
        "mean_return_50": 0.1,  # 0.064; native against itself from 1e-6 perturbations: 0.009-0.106
    },
    "swimmer": {
        "reset_obs": 1e-6,  # 3.5e-9
        "return_10": 3e-6,  # 1.3e-6
        "return_50": 3e-5,  # 1.6e-5
        "mean_return_50": 4e-6,  # 2e-6
    },
    "inverted_pendulum": {
        "reset_obs": 1e-6,  # 4.6e-10
        "return_10": 1e-6,  # 0: 1 per step until the same termination step (3-24)
        "return_50": 1e-6,  # 0
        "mean_return_50": 1e-6,  # 0
    },
    "inverted_double_pendulum": {
        "reset_obs": 1e-6,  # 1.5e-8
        "return_10": 1e-6,  # 1.8e-7
        "return_50": 1e-6,  # 1.8e-7 (the episodes end within 4-11 steps)
        "mean_return_50": 1e-6,  # 1.6e-8
    },
    "humanoid": {
        "reset_obs": 2e-6,  # 8.1e-7, cinert and cvel
        "return_10": 2e-5,  # 7.0e-6
        "return_50": 1e-3,  # 5.7e-6; 3.4e-4 in one of 64 episodes tried (a contact switching)
        "mean_return_50": 1e-5,  # 2e-7
    },
    "humanoidstandup": {
        "reset_obs": 2e-6,  # 5.9e-7, cinert and cvel
        "return_10": 1e-5,  # 2.2e-6
        "return_50": 1e-2,  # 5.7e-3 (9.2 on 1606): contacts switching, as in the one-step outliers
        "mean_return_50": 2e-4,  # 5.3e-5 (4.3e-4 at Newton 4 / 8)
    },
}


#: Ant: its random actions (gear 150) make the feet hit the floor hard and the torso leave the
#: healthy z range within 13-50 steps, and the bounces amplify any difference. Native against
#: itself, from states perturbed once by uniform noise on qpos and qvel (scripts/fidelity_spread.py):
#: by 1e-6, 3-4 of 64 episodes end at another step and an episode's 50-step return differs by up
#: to 19.8 (1 + |R|); by 1e-4, 25-27 episodes end elsewhere. MJX's own one-step error on the
#: observation has a median of 2.5e-5 (90th percentile 6.6e-4, worst 0.045): the Ant's outliers,
#: one step (samples over a tolerance) and open loop (episodes ending at another step or over a
#: return's tolerance), are at most native's own from states perturbed by that much, by the same
#: checks, measured in the test: one step MJX 20 against native 30-40; open loop MJX 29, native 29.
SPREAD_EPS = {"ant": 2.5e-5}


def roll_native(env, actions: np.ndarray, eps: float = 0.0):
    """Episodes of native ``env`` from reset seeds ``OPEN_LOOP_SEED + i`` (their ``qpos`` and
    ``qvel`` perturbed once by uniform noise of ``eps``) under ``actions[T, n, nu]``, to a
    termination: ``(start states, reset observations, rewards[T, n], lengths[n])``."""
    steps, n = actions.shape[:2]
    rng = np.random.default_rng(OPEN_LOOP_SEED)
    starts, reset_obs = [], []
    rewards, length = np.zeros((steps, n)), np.full(n, steps)
    for i in range(n):
        obs, _ = env.reset(seed=OPEN_LOOP_SEED + i)
        if eps:
            qpos, qvel, _ = physics_state(env)
            env.unwrapped.set_state(
                qpos + rng.uniform(-eps, eps, qpos.shape), qvel + rng.uniform(-eps, eps, qvel.shape)
            )
        starts.append(physics_state(env))
        reset_obs.append(obs)
        for t in range(steps):
            _, rewards[t, i], terminated, _, _ = env.step(actions[t, i])
            if terminated:
                length[i] = t + 1
                break
    return starts, reset_obs, rewards, length


def native_env(task) -> gymnasium.Env:
    """``gymnasium.make`` of the task's v5 env, with the MJX task's solver settings."""
    env = make_native(task.name, like=task.env)
    assert env.unwrapped.model.opt.solver == task.env.mj_model.opt.solver
    return env


def obs_parts(name: str, obs: np.ndarray) -> dict[str, np.ndarray]:
    """``{"obs": obs}``, or the humanoids' observation split into its parts."""
    if not name.startswith("humanoid"):
        return {"obs": obs}
    bounds = np.cumsum([0, *HUMANOID_OBS_PARTS.values()])
    assert obs.shape[-1] == bounds[-1]
    return {f"obs/{k}": obs[..., a:b] for k, a, b in zip(HUMANOID_OBS_PARTS, bounds[:-1], bounds[1:], strict=True)}


#: The floor of every tolerance: a quantity held to it (a function of the action alone, such as
#: ``reward_ctrl``, or one measured exact) gets no outliers.
FLOOR = 1e-6


def check_samples(checks, failures, outliers=0, outlier_tol=None, exact=()) -> None:
    """``checks``: ``{label: (ours, ref, tol)}``, arrays with a leading sample axis. Appends to
    ``failures`` unless ``|ours - ref| <= tol * (1 + |ref|)`` everywhere, or everywhere but in
    at most ``outliers`` samples (counted over all the quantities at once: a sample over on two
    quantities is one outlier), where ``outlier_tol`` holds; the quantities in ``exact`` get none."""
    over = None
    for label, (ours, ref, tol) in checks.items():
        ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
        err = sample_errors(ours, ref)
        idx = np.unravel_index(np.argmax(err), err.shape)
        per_sample = err.reshape(len(err), -1).max(1) if err.ndim else err[None]
        line = (
            f"{label}: worst |mjx - native| / (1 + |native|) = {err[idx]:.3g} at {tuple(map(int, idx))}"
            f" (mjx {ours[idx]:.7g}, native {ref[idx]:.7g}); tol {tol:g}"
        )
        exceed = per_sample > tol
        over = exceed if over is None else over | exceed
        print(line + (f"; samples over it {np.flatnonzero(exceed).tolist()}" if exceed.any() else ""))
        if exceed.any() and (not outliers or label in exact or per_sample.max() > outlier_tol):
            failures.append(line + (f" (outliers within {outlier_tol:g}, none on {sorted(exact)})" if outliers else ""))
    if outliers:
        print(f"samples over a tolerance: {np.flatnonzero(over).tolist()} (at most {outliers})")
        if over.sum() > outliers:
            failures.append(
                f"{int(over.sum())} samples over a tolerance, {np.flatnonzero(over).tolist()}; at most {outliers}"
            )


def one_step_failures(task) -> list[str]:
    """One MJX step of ``task`` (a ``CompiledTask``) from native states spread over episodes,
    against the native step with the same action and the same solver settings and cone: the
    lines of the comparisons that fail (``ONE_STEP_TOL``, ``ONE_STEP_OUTLIERS``)."""
    name = task.name
    native_gym = native_env(task)
    fields = task.env.fields_before
    samples = ONE_STEP_SAMPLES_OF.get(name, ONE_STEP_SAMPLES)
    native = collect_transitions(native_gym, samples, STRIDE[name], SEED, fields)
    n = task.batch_size
    assert samples % n == 0
    chunks = []
    for i in range(0, samples, n):
        rows = slice(i, i + n)
        state = task.init(native.qpos[rows], native.qvel[rows], native.qacc_warmstart[rows])
        # The fields the reward reads from before the step (Ant's and Humanoid's positions) as
        # Gymnasium's data held them: from the previous step's last substep, not at this qpos.
        given = {f: np.asarray(native.before[f][rows], np.float32) for f in fields}
        state = state.replace(physics=state.physics.replace(**given))
        chunks.append(jax.device_get(task.step(state, native.action[rows])))
    out = jax.tree.map(lambda *x: np.concatenate(x), *chunks)

    tol = ONE_STEP_TOL[name]
    terms = sorted(k for k in out.metrics if k.startswith("reward_"))
    others = sorted(k for k in native.info if not k.startswith("reward_"))
    assert terms == sorted(k for k in native.info if k.startswith("reward_")), "reward terms named as in info"
    assert set(others) <= set(out.metrics), f"scalar info entries not reported: {set(others) - set(out.metrics)}"
    ours = {**obs_parts(name, out.obs), "reward": out.reward, **{k: out.metrics[k] for k in terms}}
    ref = {**obs_parts(name, native.obs), "reward": native.reward, **{k: native.info[k] for k in terms}}
    assert set(tol) == set(ours) | {"info"}, "a tolerance for every compared quantity"
    checks = {k: (ours[k], ref[k], tol[k]) for k in ours}
    checks.update({f"info {k}": (out.metrics[k], native.info[k], tol["info"]) for k in others})
    failures: list[str] = []
    exact = [k for k, (_, _, t) in checks.items() if t <= FLOOR]  # action-only and exact terms: no outliers
    outliers, outlier_tol = one_step_outliers(name), ONE_STEP_OUTLIER_TOL.get(name)
    if name in SPREAD_EPS:  # as many as native has against itself, within its own worst
        outliers, outlier_tol = native_one_step_spread(name, native_gym, native, SPREAD_EPS[name], checks)
        print(
            f"native against itself from states perturbed by {SPREAD_EPS[name]:g}: {outliers} over, worst {outlier_tol:.3g}"
        )
    check_samples(checks, failures, outliers, outlier_tol, exact)
    native_gym.close()
    mismatched = np.flatnonzero(np.asarray(out.terminated) != native.terminated)
    print(f"terminated: {int(native.terminated.sum())} native terminations, {mismatched.size} mismatches")
    if mismatched.size:
        failures.append(f"terminated differs at samples {mismatched.tolist()}")
    return failures


@pytest.mark.parametrize("name", TIERED_TASKS)
def test_one_step_matches_native(name, compiled_task):
    """From native states spread over episodes, one MJX step (``frame_skip`` physics steps)
    with the same action gives the native observation, reward, termination, reward terms and
    other scalar info entries."""
    task = compiled_task(name)
    failures = one_step_failures(task)
    assert not failures, "\n".join(failures)
    assert task.traces == {"start": 1, "step": 1}, f"compiled once, shared with the contract test: {task.traces}"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ant"])
def test_the_ant_with_pyramidal_cones_fails_the_one_step_check(name, compiled_task):
    """The negative control of the Ant's one-step test: with the file's pyramidal friction cones
    on both engines (MJX orients each contact's pyramid otherwise, conftest.MJX_OPTIONS), the
    same comparison must fail: more samples over the tolerances than native has against itself
    (measured: 75 against 30)."""
    failures = one_step_failures(compiled_task(name, cone="pyramidal"))
    print("\n".join(failures))
    assert any("samples over a tolerance" in line for line in failures), failures


@pytest.mark.parametrize("name", OPEN_LOOP_TASKS)
def test_open_loop_return_matches_native(name, compiled_task):
    """From batch-size native reset states and the same seeded random actions, 50 MJX steps
    give the native reset observation, termination step and return (up to the termination)."""
    task = compiled_task(name)
    env, n = task.env, task.batch_size
    rng = np.random.default_rng(OPEN_LOOP_SEED)
    actions = rng.uniform(env.action_low, env.action_high, (OPEN_LOOP_STEPS, n, env.action_size)).astype(np.float32)

    native = native_env(task)
    starts, reset_obs, ref_rewards, ref_length = roll_native(native, actions)
    if name in SPREAD_EPS:  # the reference against itself, from its reset states perturbed once
        spread = roll_native(native, actions, SPREAD_EPS[name])
    native.close()

    state = task.init(*(np.stack(x) for x in zip(*starts, strict=True)))
    obs0 = np.asarray(state.obs)
    rewards, terminated = [], []
    for t in range(OPEN_LOOP_STEPS):
        state = task.step(state, actions[t])
        rewards.append(np.asarray(state.reward))
        terminated.append(np.asarray(state.terminated))
    terminated = np.stack(terminated)
    length = np.where(terminated.any(0), terminated.argmax(0) + 1, OPEN_LOOP_STEPS)
    rewards = np.where(np.arange(OPEN_LOOP_STEPS)[:, None] < length, np.stack(rewards), 0.0)

    tol = OPEN_LOOP_TOL[name]
    failures: list[str] = []
    check_samples({"reset obs": (obs0, np.stack(reset_obs), tol["reset_obs"])}, failures)
    returns, ref_returns = rewards.sum(0), ref_rewards.sum(0)
    print(f"episode lengths: native {np.unique(ref_length).tolist()}, {np.sum(length != ref_length)} differ")
    print(
        f"50-step returns: native mean {ref_returns.mean():.5g}, |mjx - native| max {np.abs(returns - ref_returns).max():.3g}"
    )

    # An episode that ends at another step is an outlier (its returns then differ too), counted
    # with those over a return's tolerance: at most as many as native has against itself (SPREAD_EPS).
    def episodes(rewards, length):
        return {
            "termination step": (length, ref_length, 0.0),
            "return_10": (rewards[:10].sum(0), ref_rewards[:10].sum(0), tol["return_10"]),
            "return_50": (rewards.sum(0), ref_returns, tol["return_50"]),
        }

    checks = episodes(rewards, length)
    outliers = 0
    if name in SPREAD_EPS:  # as many outliers as native has against itself, by the same checks
        outliers = count_over(episodes(*spread[2:]))
        print(f"native against itself from states perturbed by {SPREAD_EPS[name]:g}: {outliers} outliers")
        assert outliers < 3 * n // 4, "the spread leaves the comparison something to catch"
    check_samples(checks, failures, outliers, np.inf)
    check_samples({"mean_return_50": (returns.mean()[None], ref_returns.mean()[None], tol["mean_return_50"])}, failures)
    assert not failures, "\n".join(failures)
    assert task.traces == {"start": 1, "step": 1}, f"compiled once, shared with the contract test: {task.traces}"
