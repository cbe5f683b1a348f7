"""What calling MuJoCo from inside the compiled program costs per call, on each of the native
backend's two ways (the XLA FFI call and the Python callback), beside the physics alone.

    python scripts/native_call_cost.py [--env halfcheetah] [--num-envs 8 64 1024] [--steps 2000]

For each env count, three figures per step of the whole batch, measured back to back in one
process: ``physics`` is a bare ``mujoco.batch.Batch`` stepped from a Python loop (``frame_skip``
substeps, the task's threads; no observation, no reward); ``ffi`` and ``callback`` are the task's
own step (physics, observation, reward, failure checks) vmapped over the batch, ``--steps`` of
them in one jitted ``lax.scan``. The FFI library also times its own ``mjb_step`` calls: the FFI call's ``overhead`` is its time
less that; the callback's is its time less the Python loop's.
"""

from __future__ import annotations

import argparse
import os
import time

import ppo_jax  # noqa: F401  (first: the process's XLA settings)

# isort: split

import jax
import jax.numpy as jnp
import mujoco.batch
import numpy as np

import envs
from envs import native_ffi


def physics_alone(task: envs.Env, n: int, steps: int) -> float:
    """Seconds per step of a bare batch of ``n`` simulations of the task's model."""
    phys = task.physics
    b = mujoco.batch.Batch(phys.model, nsim=n, nthread=phys.threads, persistent=phys.rne)
    b.reset()
    rng = np.random.default_rng(0)
    ctrl = rng.uniform(task.action_low, task.action_high, (n, task.action_size))
    b.ctrl[:] = ctrl
    b.step(nstep=task.frame_skip)
    t0 = time.perf_counter()
    for _ in range(steps):
        b.ctrl[:] = ctrl
        b.step(nstep=task.frame_skip)
    return (time.perf_counter() - t0) / steps


def task_steps(name: str, call: str, n: int, steps: int) -> tuple[float, float]:
    """Seconds per step of the task's own native step of ``n`` envs, called by ``call``, and of
    the physics inside it (``mjb_step``, timed by the FFI library; NaN for the callback)."""
    os.environ["PPO_JAX_NATIVE_CALL"] = call
    task = envs.make(name, backend="native")
    assert task.physics.call == call, task.physics.call_why
    state = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    action = jnp.asarray(np.random.default_rng(0).uniform(task.action_low, task.action_high, (n, task.action_size)))

    @jax.jit
    def run(s):
        return jax.lax.scan(lambda s, _: (jax.vmap(task.step)(s, action), None), s, None, length=steps)[0]

    jax.block_until_ready(run(state))  # compiled, and warm
    inside = native_ffi.load().ppo_physics_ns if call == "ffi" else lambda: 0
    ns0, t0 = inside(), time.perf_counter()
    jax.block_until_ready(run(state))
    wall, physics = time.perf_counter() - t0, (inside() - ns0) * 1e-9
    return wall / steps, physics / steps if call == "ffi" else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[8, 64, 1024])
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    task = envs.make(args.env, backend="native")
    print(f"{args.env}, {task.physics.threads} threads: microseconds per step of the whole batch")
    head = ("envs", "physics (loop)", "ffi", "its physics", "ffi overhead", "callback", "callback overhead")
    print("  ".join(f"{h:>14}" for h in head))
    for n in args.num_envs:
        steps = max(50, args.steps * 8 // n)
        bare = physics_alone(task, n, steps)
        (ffi, inside), (callback, _) = task_steps(args.env, "ffi", n, steps), task_steps(args.env, "callback", n, steps)
        us = [1e6 * x for x in (bare, ffi, inside, ffi - inside, callback, callback - bare)]
        print(f"{n:>14}" + "".join(f"  {u:14.1f}" for u in us), flush=True)


if __name__ == "__main__":
    main()
