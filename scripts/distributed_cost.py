"""What training over two processes costs against one process with two devices.

    python scripts/distributed_cost.py [--envs pointmass halfcheetah] [--backend mjx]
        [--chunks 3] [--reduces 200] [--json out.json]

For each task's preset (``--train KEY=VALUE`` overrides applied) it starts, one after
the other on this machine:

- **one process, two host devices** (``PPO_JAX_HOST_DEVICES=2``): the collectives
  stay inside the process;
- **two processes on localhost, one host device each**, joined by
  ``jax.distributed`` (CPU collectives over gloo, through TCP on the loopback);
- **two lone processes at once, one host device each, no collectives**: each
  trains half the envs alone, so each device does what it does in the layouts
  above. Against one process, this is what two processes cost on a shared
  machine (their thread pools compete for the cores) before any collective.

Both run the same program at the same global batch (the test suite checks that they
end with the same parameters). Each times ``--chunks`` warm calls of the compiled
chunk, and ``--reduces`` all-reduces (``lax.pmean`` over the mesh, as the algorithms
average gradients) of a vector the size of the task's parameters and of one scalar.
The difference per iteration over the number of gradient all-reduces per iteration
is what crossing processes costs per update.

``--unpacked`` adds both joined layouts again with ``Context.mean`` averaging
leaf by leaf (``lax.pmean`` of the pytree, as before it packed each dtype's
leaves into one vector): XLA:CPU runs each operand of a tuple all-reduce as its
own collective, which is what the packing saves.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, _, value = pair.partition("=")
        parsed = json.loads(value)
        out[key] = tuple(parsed) if isinstance(parsed, list) else parsed
    return out


def _worker_config(args: argparse.Namespace):
    """The worker's ``TrainConfig`` (the task's preset, ``--train`` applied), after joining the other processes."""
    import jax

    import ppo_jax

    if args.processes > 1:
        jax.distributed.initialize(
            coordinator_address=args.coordinator, num_processes=args.processes, process_id=args.process_id
        )
    cfg = ppo_jax.preset(
        args.env,
        backend=args.backend,
        output_dir=None,
        progress=False,
        num_devices=args.devices,
        **_overrides(args.train),
    )
    if args.unpacked:
        import ppo_jax.algos.base as base

        base.pmean_packed = jax.lax.pmean
    if args.lone:  # one device's share of the two-device run, alone
        cfg = cfg.replace(num_envs=cfg.num_envs // 2)
    return cfg


def _time_chunks(trainer, chunks: int) -> tuple:
    """``(state, compile_s, times)``: the chunk's compile time and the seconds of ``chunks`` warm calls."""
    import jax

    state = trainer.place(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    t0 = time.perf_counter()
    chunk = trainer.compile_chunk(state)
    compile_s = time.perf_counter() - t0
    state, _ = chunk(state)
    jax.block_until_ready(state)
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        state, metrics = chunk(state)
        jax.block_until_ready((state, metrics))
        times.append(time.perf_counter() - t0)
    return state, compile_s, times


def _seconds_per_reduce(trainer, width: int, reduces: int) -> float:
    """Seconds per ``lax.pmean`` over the trainer's mesh of a ``float32[width]`` vector."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec

    from ppo_jax.core.trainer import AXIS

    mesh = trainer.mesh
    n = len(trainer.devices)

    def body(x):
        return jax.lax.fori_loop(0, reduces, lambda i, v: jax.lax.pmean(v, AXIS) + 1.0, x)

    fn = jax.jit(
        jax.shard_map(body, mesh=mesh, in_specs=PartitionSpec(AXIS), out_specs=PartitionSpec(AXIS), check_vma=False),
    )
    x = jax.jit(lambda: jnp.zeros((n, width), jnp.float32), out_shardings=NamedSharding(mesh, PartitionSpec(AXIS)))()
    jax.block_until_ready(fn(x))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(x))
    return (time.perf_counter() - t0) / reduces


def worker(args: argparse.Namespace) -> None:
    """One process of a layout: times the chunk and the all-reduces, and prints process 0's ``RESULT`` line."""
    import ppo_jax  # noqa: F401  (host devices from PPO_JAX_HOST_DEVICES)

    # isort: split
    import jax
    import numpy as np

    from ppo_jax.core.trainer import make_train

    cfg = _worker_config(args)
    trainer = make_train(cfg)
    state, compile_s, times = _time_chunks(trainer, args.chunks)
    n = len(trainer.devices)
    size = sum(int(np.size(x)) for x in jax.tree.leaves(state.params))
    record = {
        "env": args.env,
        "processes": jax.process_count(),
        "devices": n,
        "iteration_s": float(np.median(times)) / cfg.iterations_per_chunk,
        "compile_s": compile_s,
        "gradient_reduces_per_iteration": (cfg.num_minibatches or 1) * (cfg.update_epochs or 1),
        "param_count": size,
        "reduce_params_s": _seconds_per_reduce(trainer, size, args.reduces),
        "reduce_scalar_s": _seconds_per_reduce(trainer, 1, args.reduces),
        "batch": cfg.batch_size,
    }
    if jax.process_index() == 0:
        print("RESULT " + json.dumps(record), flush=True)


def launch(args: argparse.Namespace, env_name: str, processes: int, lone: bool = False, unpacked: bool = False) -> dict:
    """Runs one worker layout and returns process 0's record."""
    base = [sys.executable, os.path.abspath(__file__), "--worker", "--env", env_name, "--backend", args.backend]
    base += ["--unpacked"] if unpacked else []
    base += ["--chunks", str(args.chunks), "--reduces", str(args.reduces), "--train", *args.train]
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f]
    env = {**os.environ, "XLA_FLAGS": " ".join(flags), "PPO_JAX_HOST_DEVICES": str(2 // processes)}
    if lone:
        cmds = [[*base, "--devices", "1", "--lone"] for _ in range(processes)]
    elif processes == 1:
        cmds = [[*base, "--devices", "2"]]
    else:
        coordinator = f"127.0.0.1:{_free_port()}"
        cmds = [
            [*base, "--devices", "1", "--processes", "2", "--process-id", str(i), "--coordinator", coordinator]
            for i in range(processes)
        ]
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for c in cmds]
    outs = [p.communicate(timeout=3600) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        if p.returncode:
            raise SystemExit(f"worker failed ({p.returncode}):\n{err[-3000:]}")
    line = next(x for x in outs[0][0].splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT ") :])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["pointmass", "halfcheetah"])
    parser.add_argument("--env", help=argparse.SUPPRESS)
    parser.add_argument("--backend", default="mjx", choices=("mjx", "native"))
    parser.add_argument("--chunks", type=int, default=3)
    parser.add_argument("--reduces", type=int, default=200)
    parser.add_argument("--train", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--unpacked", action="store_true", help="also time both joined layouts leaf by leaf")
    parser.add_argument("--json")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--devices", type=int, default=2, help=argparse.SUPPRESS)
    parser.add_argument("--processes", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--coordinator", help=argparse.SUPPRESS)
    parser.add_argument("--lone", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return

    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores; backend {args.backend}")
    print(
        "| task | layout | time per iteration | gradient all-reduces per iteration | params "
        "| pmean of the params | pmean of a scalar | against one process, per iteration | per gradient all-reduce |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for env_name in args.envs:
        one, two, lone = launch(args, env_name, 1), launch(args, env_name, 2), launch(args, env_name, 2, lone=True)
        rows += [{**one, "layout": "one"}, {**two, "layout": "two"}, {**lone, "layout": "lone"}]
        layouts = [
            (one, "1 process x 2 devices"),
            (two, "2 processes x 1 device"),
            (lone, "2 lone processes x 1 device, half the envs each"),
        ]
        if args.unpacked:
            one_u, two_u = launch(args, env_name, 1, unpacked=True), launch(args, env_name, 2, unpacked=True)
            rows += [{**one_u, "layout": "one, leaf by leaf"}, {**two_u, "layout": "two, leaf by leaf"}]
            layouts += [(one_u, "1 process x 2 devices, leaf by leaf"), (two_u, "2 processes x 1 device, leaf by leaf")]
        n = one["gradient_reduces_per_iteration"]
        for r, label in layouts:
            extra = r["iteration_s"] - one["iteration_s"]
            reduces = (
                "| | " if r is lone else f"| {r['reduce_params_s'] * 1e6:.0f} us | {r['reduce_scalar_s'] * 1e6:.0f} us "
            )
            print(
                f"| {env_name} | {label} | {r['iteration_s'] * 1e3:.1f} ms | {n} | {one['param_count']:,} "
                + reduces
                + ("| | |" if r is one else f"| {extra * 1e3:+.1f} ms | {extra / n * 1e6:+.0f} us |"),
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
