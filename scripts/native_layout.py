"""The native backend's trainer on one device or split over two, side by side.

    python scripts/native_layout.py [--env halfcheetah] [--num-envs 256 1024] [--chunks 3]

The trainer runs the native backend on one device (``resolve_devices``): its
``mujoco.batch`` threads use the cores. This script measures the alternative it
refuses, each host device stepping its half of the batch in its own ``Batch`` inside
the chunk's ``shard_map``. That layout needs ``PJRT_NPROC=3`` (with one or two PJRT
threads per device the callback inside the ``shard_map`` never returns), a setting
the trainer cannot have, since MJX's solver stalls with it at large batches
(docs/BENCHMARKS.md, "Large batches").

Each layout runs in a child process of its own, because ``PJRT_NPROC`` must be set
before JAX starts: one device with a ``Batch`` of every core's threads, two devices
with one thread each, two with two each, then one device again to bracket the VM's
drift. Each prints the preset trainer's env steps/s and CPU time / wall time over
``--chunks`` timed chunks (after compiling and one warm-up chunk).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

LAYOUTS = (  # (devices, Batch threads per device, PJRT_NPROC)
    (1, None, "1"),
    (2, 1, "3"),
    (2, 2, "3"),
    (1, None, "1"),
)


def child(env: str, num_envs: list[int], chunks: int, devices: int, threads: int | None) -> None:
    import ppo_jax  # sets XLA_FLAGS (one host device per core) before JAX starts

    # isort: split

    import jax

    from ppo_jax.core import trainer as trainer_module

    if devices > 1:  # the layout the trainer refuses: split the batch over the host devices
        trainer_module.resolve_devices = lambda cfg: tuple(jax.local_devices()[:devices])
    for n in num_envs:
        kwargs = {} if threads is None else {"threads": threads}
        cfg = ppo_jax.preset(env, backend="native", num_envs=n, output_dir=None, progress=False, env_kwargs=kwargs)
        cfg = cfg.replace(iterations_per_chunk=2)
        trainer = ppo_jax.make_train(cfg)
        state = trainer.place(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
        chunk = trainer.compile_chunk(state)
        state, _ = chunk(state)
        jax.block_until_ready(state)
        cpu0, t0 = time.process_time(), time.perf_counter()
        for _ in range(chunks):
            state, _ = chunk(state)
        jax.block_until_ready(state)
        wall = time.perf_counter() - t0
        row = {
            "env": env,
            "num_envs": n,
            "devices": len(trainer.devices),
            "threads_per_batch": trainer.env.unwrapped.physics.threads,
            "pjrt_nproc": os.environ.get("PJRT_NPROC"),
            "trainer_steps_per_s": chunks * cfg.steps_per_chunk / wall,
            "cpu_over_wall": (time.process_time() - cpu0) / wall,
        }
        print(json.dumps(row), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--chunks", type=int, default=3, help="timed chunks (2 iterations each) per row")
    parser.add_argument("--child", nargs=2, type=int, metavar=("DEVICES", "THREADS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        devices, threads = args.child
        child(args.env, args.num_envs, args.chunks, devices, threads or None)
        return
    print(f"{args.env}, native backend: env steps/s of the preset trainer (CPU time / wall)")
    for devices, threads, nproc in LAYOUTS:
        cmd = [sys.executable, __file__, "--env", args.env, "--chunks", str(args.chunks), "--num-envs"]
        cmd += [str(n) for n in args.num_envs] + ["--child", str(devices), str(threads or 0)]
        out = subprocess.run(cmd, env={**os.environ, "PJRT_NPROC": nproc}, capture_output=True, text=True, timeout=1800)
        rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
        if out.returncode or not rows:
            raise RuntimeError(f"layout {devices} devices x {threads} threads failed:\n{out.stderr[-2000:]}")
        cells = ", ".join(
            f"{r['num_envs']} envs {r['trainer_steps_per_s']:,.0f} ({r['cpu_over_wall']:.2f})" for r in rows
        )
        print(f"{devices} device(s), {rows[0]['threads_per_batch']}-thread Batch each, PJRT_NPROC={nproc}: {cells}")


if __name__ == "__main__":
    main()
