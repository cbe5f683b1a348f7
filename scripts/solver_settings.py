"""Raw MJX physics throughput of each task under several solver settings.

    python scripts/solver_speed.py --env halfcheetah hopper --num-envs 256 \
        --settings newton:4:8 newton:100:50 newton:1:4

Steps ``num_envs`` environments with uniform random actions for ``--steps``
env steps in a ``lax.scan`` under ``jit(vmap)``, after one warm-up call, and
prints env steps/s and physics steps/s (env steps x frame skip). No policy,
no learning: the ceiling for the trainer.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

import envs
import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before the backend starts)


def measure(name: str, num_envs: int, steps: int, solver: str, iterations: int, ls_iterations: int) -> dict:
    task = envs.make(name, solver=solver, iterations=iterations, ls_iterations=ls_iterations)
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
    wall = time.perf_counter() - t0
    env_sps = num_envs * steps / wall
    return {
        "env": name,
        "num_envs": num_envs,
        "solver": f"{solver}:{iterations}:{ls_iterations}",
        "env_steps_per_s": env_sps,
        "physics_steps_per_s": env_sps * task.frame_skip,
        "compile_s": compile_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=["halfcheetah"])
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=50, help="env steps per timed call")
    parser.add_argument(
        "--settings", nargs="+", default=["newton:4:8", "newton:100:50"], help="solver:iterations:ls_iterations"
    )
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    rows = []
    for name in args.env:
        for setting in args.settings:
            solver, it, ls = setting.split(":")
            rows.append(measure(name, args.num_envs, args.steps, solver, int(it), int(ls)))
            r = rows[-1]
            print(
                f"{r['env']:<16} {r['solver']:<14} {r['env_steps_per_s']:>10,.0f} env/s "
                f"{r['physics_steps_per_s']:>10,.0f} physics/s  compile {r['compile_s']:.0f}s",
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
