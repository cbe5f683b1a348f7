"""Speed and fidelity of each task's MJX solver settings, for choosing them.

    python scripts/solver_settings.py --env halfcheetah hopper --num-envs 256 \
        --settings newton:1:4 newton:4:8 newton:100:50 --json solver.json

For every task and ``solver:iterations:ls_iterations`` setting:

- speed: ``num_envs`` environments stepped with uniform random actions for
  ``--steps`` env steps in a ``lax.scan`` under ``jit(vmap)``, timed after one
  warm-up call: env steps/s and physics steps/s (env steps x frame skip). No
  policy, no learning: the ceiling for the trainer.
- fidelity: ``--samples`` native states from seeded random-action rollouts of
  the real Gymnasium env (``gymnasium.make("<Task>-v5")`` with the file's own
  solver, PGS for the humanoids); the MJX task with this setting continues from
  each (``reset_to`` with the native warm start) for one step with the native
  action. Reported: the largest observation error ``|mjx - native| / (1 +
  |native|)`` over all samples and entries, its 99th percentile over samples,
  and the largest and the mean absolute reward error. This is what a user
  comparing with Gymnasium sees, solver and float32 differences together
  (``tests/test_fidelity.py`` checks MJX against native MuJoCo run with the same
  solver).

One table row per (task, setting); ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

import envs
import ppo_jax  # noqa: F401  (sets the XLA:CPU defaults before the backend starts)
from envs.reference import collect_transitions, make_native

#: One native sample every STRIDE steps, spreading them over episode times.
STRIDE = 3


def speed(task: envs.Env, num_envs: int, steps: int) -> dict:
    env = envs.wrap_for_eval(task, num_envs, episode_length=10**9)  # no resets inside the measurement
    low, high = task.action_low, task.action_high

    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, task.action_size), minval=low, maxval=high)
            return env.step(s, a), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    fn = jax.jit(run).lower(state, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(fn(state, jax.random.PRNGKey(1)))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(state, jax.random.PRNGKey(2)))
    env_sps = num_envs * steps / (time.perf_counter() - t0)
    return {
        "env_steps_per_s": env_sps,
        "physics_steps_per_s": env_sps * task.frame_skip,
        "compile_s": compile_s,
    }


def fidelity(task: envs.Env, native: envs.reference.Transitions) -> dict:
    def one_step(qpos, qvel, warm, action):
        return task.step(task.reset_to(qpos, qvel, warm), action)

    f32 = lambda x: np.asarray(x, np.float32)
    out = jax.jit(jax.vmap(one_step))(f32(native.qpos), f32(native.qvel), f32(native.qacc_warmstart), native.action)
    obs_err = np.abs(np.asarray(out.obs, np.float64) - native.obs) / (1.0 + np.abs(native.obs))
    obs_err = np.where(np.isfinite(out.obs), obs_err, np.inf).max(axis=1)
    reward_err = np.abs(np.asarray(out.reward, np.float64) - native.reward)
    return {
        "obs_err_max": float(obs_err.max()),
        "obs_err_p99": float(np.quantile(obs_err, 0.99)),
        "reward_err_max": float(reward_err.max()),
        "reward_err_mean": float(reward_err.mean()),
        "terminated_mismatches": int((np.asarray(out.terminated) != native.terminated).sum()),
    }


def file_settings(name: str) -> str:
    import mujoco

    opt = make_native(name).unwrapped.model.opt
    solver = {int(v): k for k, v in envs.mujoco.SOLVERS.items()} | {int(mujoco.mjtSolver.mjSOL_PGS): "pgs"}
    return f"{solver[int(opt.solver)]}:{opt.iterations}:{opt.ls_iterations}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=["halfcheetah"])
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=50, help="env steps per timed call")
    parser.add_argument(
        "--settings",
        nargs="+",
        default=["newton:1:4", "newton:2:4", "newton:4:8", "newton:100:50"],
        help="solver:iterations:ls_iterations",
    )
    parser.add_argument("--samples", type=int, default=256, help="native states for the fidelity columns (0: none)")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    rows = []
    print(
        f"{'task':<16} {'setting':<14} {'env steps/s':>12} {'physics/s':>10} {'compile':>8}"
        f" {'obs err max':>12} {'p99':>9} {'reward err max':>15} {'mean':>9}",
        flush=True,
    )
    for name in args.env:
        native = None
        if args.samples:
            gym_env = make_native(name)
            native = collect_transitions(gym_env, args.samples, STRIDE, seed=0)
            gym_env.close()
        print(f"{name}: the file's settings are {file_settings(name)}", flush=True)
        for setting in args.settings:
            solver, it, ls = setting.split(":")
            task = envs.make(name, solver=solver, iterations=int(it), ls_iterations=int(ls))
            row = {"env": name, "num_envs": args.num_envs, "setting": setting, **speed(task, args.num_envs, args.steps)}
            if native is not None:
                row |= fidelity(task, native)
            rows.append(row)
            line = (
                f"{name:<16} {setting:<14} {row['env_steps_per_s']:>12,.0f} {row['physics_steps_per_s']:>10,.0f}"
                f" {row['compile_s']:>7.0f}s"
            )
            if native is not None:
                line += (
                    f" {row['obs_err_max']:>12.2e} {row['obs_err_p99']:>9.2e}"
                    f" {row['reward_err_max']:>15.2e} {row['reward_err_mean']:>9.2e}"
                )
            print(line, flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
