"""Where the chunk's compile time goes: lower+compile seconds of its parts, on one device.

    python scripts/compile_breakdown.py [--env halfcheetah] [--num-envs 128] [--unroll 32]

Each line compiles one program from scratch (no persistent cache):

- ``task.step under vmap``: the batched physics step alone;
- ``Batch.reset``: a fresh batched reset (for MJX tasks, ``mjx.forward``);
- ``AutoReset.refresh``: redrawing the used reset states (the reset above inside a ``lax.cond``);
- ``scan of wrapped steps``: ``--unroll`` steps of the training env, no refresh;
- ``refresh + scan``: the same scan after a refresh, as in every rollout;
- ``trainer chunk``: the whole training chunk of the task's preset at these sizes.

For a task that skips ``mjx.forward`` at reset (``reset_forward = False``:
HalfCheetah, Hopper), the reset and the chunk are compiled a second time with
the forward pass put back, on a second instance of the task, so that one run
shows what skipping it saves.

Compile time on XLA:CPU grows with the size of the program, so the
differences show what each part adds.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from typing import Any

os.environ.setdefault("PPO_JAX_HOST_DEVICES", "1")

import ppo_jax  # noqa: E402  (sets the XLA:CPU device count before jax starts)

# isort: split

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402


def compile_s(fn: Callable[..., Any], *args: Any) -> float:
    t0 = time.perf_counter()
    jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--num-envs", type=int, default=128)
    parser.add_argument("--unroll", type=int, default=32)
    args = parser.parse_args()

    task = envs.make(args.env)
    n, key = args.num_envs, jax.random.PRNGKey(0)
    env = envs.wrap_for_training(task, n)
    batch = envs.wrappers.Batch(task, n)
    action = jnp.zeros((n, task.action_size))
    state = jax.jit(env.reset)(key)

    def scan(refresh: bool) -> Callable[[Any], Any]:
        def run(s: Any) -> Any:
            s = env.refresh(s) if refresh else s
            return jax.lax.scan(lambda c, _: (env.step(c, action), None), s, None, length=args.unroll)[0]

        return run

    cfg = ppo_jax.preset(
        args.env, num_envs=n, unroll_length=args.unroll, output_dir=None, progress=False, num_devices=1
    )
    trainer = ppo_jax.make_train(cfg, task)
    parts: list[tuple[str, Callable[[], float]]] = [
        ("task.step under vmap", lambda: compile_s(lambda s: batch.step(s, action), jax.jit(batch.reset)(key))),
        ("Batch.reset", lambda: compile_s(batch.reset, key)),
        ("AutoReset.refresh", lambda: compile_s(env.refresh, state)),
        (f"scan of {args.unroll} wrapped steps", lambda: compile_s(scan(False), state)),
        (f"refresh + scan of {args.unroll} steps", lambda: compile_s(scan(True), state)),
        ("trainer chunk", lambda: compile_s(trainer.chunk, jax.jit(trainer.init)(key))),
    ]
    if not task.reset_forward:
        forced = envs.make(args.env)
        forced.reset_forward = True
        forced_trainer = ppo_jax.make_train(cfg, forced)
        parts += [
            ("Batch.reset, with mjx.forward", lambda: compile_s(envs.wrappers.Batch(forced, n).reset, key)),
            (
                "trainer chunk, with mjx.forward",
                lambda: compile_s(forced_trainer.chunk, jax.jit(forced_trainer.init)(key)),
            ),
        ]
    print(f"{args.env}, {n} envs, 1 device, jax {jax.__version__}")
    for name, measure in parts:
        print(f"{name:>32}: {measure():5.1f} s", flush=True)


if __name__ == "__main__":
    main()
