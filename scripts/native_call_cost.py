"""What calling MuJoCo from inside the compiled program costs per call, on each of the native
backend's two ways (the XLA FFI call and the Python callback), beside the physics alone.

    python scripts/native_call_cost.py [--env halfcheetah] [--num-envs 8 64 1024] [--steps 2000] [--envpool]

For each env count, three figures per step of the whole batch, measured back to back in one
process: ``physics`` is a bare ``mujoco.batch.Batch`` stepped from a Python loop (``frame_skip``
substeps, the task's threads; no observation, no reward); ``ffi`` and ``callback`` are the task's
own step (physics, observation, reward, failure checks) vmapped over the batch, ``--steps`` of
them in one jitted ``lax.scan``. The FFI library also times its own ``mjb_step`` calls: the FFI call's ``overhead`` is its time
less that; the callback's is its time less the Python loop's. ``--envpool`` adds EnvPool's step of the
same Gymnasium task (``envpool.make(..., env_type="gymnasium")``, its C++ MuJoCo envs on the same
number of threads; ``pip install envpool``), stepped from Python with the same actions, and the
ratio of its time to the FFI step's.
"""

from __future__ import annotations

import argparse
import importlib.util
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


def envpool_step(name: str, n: int, threads: int, steps: int) -> float:
    """Seconds per step of ``n`` envs of EnvPool's build of the task's Gymnasium id."""
    import envpool

    pool = envpool.make(envs.gymnasium_id(name), env_type="gymnasium", num_envs=n, num_threads=threads, seed=0)
    space = pool.action_space
    action = np.random.default_rng(0).uniform(space.low, space.high, (n, *space.shape)).astype(space.dtype)
    pool.reset()
    pool.step(action)
    t0 = time.perf_counter()
    for _ in range(steps):
        pool.step(action)
    return (time.perf_counter() - t0) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[8, 64, 1024])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--envpool", action="store_true", help="add EnvPool's step of the same task")
    args = parser.parse_args()
    if args.envpool and importlib.util.find_spec("envpool") is None:
        parser.error("--envpool needs EnvPool: pip install -c constraints.txt -e '.[bench]'")
    task = envs.make(args.env, backend="native")
    print(f"{args.env}, {task.physics.threads} threads: microseconds per step of the whole batch")
    head = ("envs", "physics (loop)", "ffi", "its physics", "ffi overhead", "callback", "callback overhead")
    head += ("envpool", "envpool / ffi") if args.envpool else ()
    print("  ".join(f"{h:>14}" for h in head))
    for n in args.num_envs:
        steps = max(50, args.steps * 8 // n)
        bare = physics_alone(task, n, steps)
        (ffi, inside), (callback, _) = task_steps(args.env, "ffi", n, steps), task_steps(args.env, "callback", n, steps)
        us = [1e6 * x for x in (bare, ffi, inside, ffi - inside, callback, callback - bare)]
        line = f"{n:>14}" + "".join(f"  {u:14.1f}" for u in us)
        if args.envpool:
            pool = envpool_step(args.env, n, task.physics.threads, steps)
            line += f"  {1e6 * pool:14.1f}  {pool / ffi:14.2f}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
