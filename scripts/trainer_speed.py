"""Steady-state training throughput of the compiled chunk, per ``--num-envs``.

    python scripts/trainer_speed.py --env halfcheetah --num-envs 256 1024 --chunks 3

For each env count: compile the chunk (timed), run one chunk to warm up, then
time ``--chunks`` chunks. Prints env steps/s and process CPU time over wall
time (how many cores were busy), and optionally writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

import ppo_jax  # noqa: F401  (sets the XLA:CPU thread default before the backend starts)
from ppo_jax.algos.ppo import make_train
from ppo_jax.config import preset


def measure(env: str, num_envs: int, chunks: int) -> dict[str, float | int | str]:
    cfg = preset(env, num_envs=num_envs, output_dir=None, progress=False)
    trainer = make_train(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    chunk = jax.jit(trainer.chunk, donate_argnums=0).lower(state).compile()
    compile_s = time.perf_counter() - t0
    state, m = chunk(state)
    jax.block_until_ready(m)
    cpu0, t0 = time.process_time(), time.perf_counter()
    for _ in range(chunks):
        state, m = chunk(state)
    jax.block_until_ready(m)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    return {
        "env": env,
        "num_envs": num_envs,
        "batch_size": cfg.batch_size,
        "trainer_steps_per_s": chunks * cfg.steps_per_chunk / wall,
        "trainer_compile_s": compile_s,
        "cpu_over_wall": cpu / wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--chunks", type=int, default=3, help="timed chunks per env count")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    rows = [measure(args.env, n, args.chunks) for n in args.num_envs]
    print(f"{platform.node()} ({os.cpu_count()} CPUs), jax {jax.__version__}, {jax.devices()[0].platform}")
    print(f"{'env':<12} {'num_envs':>8} {'steps/s':>10} {'compile s':>10} {'cpu/wall':>9}")
    for r in rows:
        print(
            f"{r['env']:<12} {r['num_envs']:>8} {r['trainer_steps_per_s']:>10,.0f} {r['trainer_compile_s']:>10.1f} {r['cpu_over_wall']:>9.2f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
