"""What a K-wide sweep costs against K separate runs of the same config.

    python scripts/sweep_cost.py [--env pointmass] [--backend mjx] [--widths 1 2 4 8] [--chunks 3]
        [--train KEY=VALUE ...]

For each width K: the compiled K-run chunk of ``ppo_jax.sweep`` (K seeds of the
task's preset, ``--train`` overrides applied) against one run's compiled chunk
(``ppo_jax.train``'s, on the devices it would use) called K times. Both are timed
over ``--chunks`` warm calls after a first, compiling one; compile times are
reported beside. The ratio ``sweep / (K x one run)`` is what a sweep costs: below
1, the sweep is cheaper than running its runs one after another.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import ppo_jax  # noqa: F401  (one XLA:CPU host device per core, as for the CLI)

# isort: split

import jax
import jax.numpy as jnp

from ppo_jax.core import program as programs
from ppo_jax.core.program import stack
from ppo_jax.core.trainer import make_train


def timed_chunks(chunk, state, calls: int) -> tuple[object, float]:
    state, _ = chunk(state)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(calls):
        state, _ = chunk(state)
    jax.block_until_ready(state)
    return state, (time.perf_counter() - t0) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="pointmass")
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--backend", default="mjx", choices=("mjx", "native"))
    parser.add_argument("--widths", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--chunks", type=int, default=3)
    parser.add_argument("--train", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--json")
    args = parser.parse_args()
    overrides = {}
    for pair in args.train:
        key, _, value = pair.partition("=")
        parsed = json.loads(value)
        overrides[key] = tuple(parsed) if isinstance(parsed, list) else parsed
    cfg = ppo_jax.preset(args.env, args.algo, backend=args.backend, output_dir=None, progress=False, **overrides)

    trainer = make_train(cfg)
    state = trainer.place(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    t0 = time.perf_counter()
    chunk = trainer.compile_chunk(state)
    single_compile = time.perf_counter() - t0
    _, single = timed_chunks(chunk, state, args.chunks)
    print(
        f"{platform.node()}: {args.env} ({args.algo}, {args.backend}), {cfg.num_envs} envs x {cfg.unroll_length} "
        f"steps, {cfg.iterations_per_chunk} iterations per chunk; one run on {len(trainer.devices)} device(s): "
        f"{single:.3f} s per chunk (compile {single_compile:.1f} s)",
        flush=True,
    )
    rows = []
    for k in args.widths:
        program = programs.build(cfg, k)
        init = jax.jit(program.trainer.init)
        stacked = stack([init(key) for key in jax.random.split(jax.random.PRNGKey(0), k)])
        stacked = program.place(stacked)
        t0 = time.perf_counter()
        compiled = program.chunk.lower(stacked).compile()
        compile_s = time.perf_counter() - t0
        _, per_chunk = timed_chunks(compiled, stacked, args.chunks)
        ratio = per_chunk / (k * single)
        rows.append(
            dict(width=k, sweep_chunk_s=per_chunk, separate_chunk_s=k * single, ratio=ratio, compile_s=compile_s)
        )
        print(
            f"K={k:3d}: sweep {per_chunk:.3f} s per chunk, K separate runs {k * single:.3f} s -> ratio {ratio:.2f} "
            f"({k * cfg.steps_per_chunk / per_chunk:,.0f} env steps/s in all; {len(program.devices)} device(s), "
            f"vmapped {program.group} at a time; compile {compile_s:.1f} s)",
            flush=True,
        )
        del stacked
        jnp.zeros(()).block_until_ready()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(config=json.loads(cfg.to_json()), single_chunk_s=single, rows=rows), f, indent=2)


if __name__ == "__main__":
    main()
