"""Env-step throughput of one task, from the bare batched step to a whole PPO trainer, ours and Brax's.

    python scripts/bench.py --env halfcheetah --num-envs 256 1024 4096 [--backend mjx native] [--json PATH]
        [--iterations N] [--iterations-per-chunk K] [--layout throughput|preset|parallel] [--no-brax]
    python scripts/bench.py --env humanoid --memory --layout parallel --num-envs 4096 8192 16384 32768 65536

Everything runs in one process. Every row trains one fixed, named layout, whatever
the task's preset says, so that a row measures one thing and stays comparable when a
preset changes: by default ``throughput`` (:data:`THROUGHPUT`, the layout the backend
ratios of docs/BENCHMARKS.md were measured on: PPO, 32-step unrolls, 4 epochs of 8
minibatches, 64x64 tanh networks, observation normalisation, 10 iterations per chunk).
For each ``--num-envs`` value n the config is ``TrainConfig(env=env, num_envs=n,
**THROUGHPUT)`` (no logging, no run directory); ``--layout preset`` takes
``ppo_jax.preset(env, num_envs=n)`` instead, the task's training preset, whose work
per iteration is whatever that preset asks for, and ``--layout parallel``
``ppo_jax.preset(env, layout="parallel", num_envs=n)``, its thousands-of-envs preset.
``--iterations-per-chunk K`` sets
``iterations_per_chunk=K``: the timed unit, not the per-iteration work.
``num_minibatches`` is lowered to a divisor of the per-device env count only where
Brax's PPO needs it (Brax splits each device's envs into minibatches; a note is
printed when that happens). Every printed row and the JSON record the layout's name
(``layout``) and its settings as they ran (``layout_settings``: the fields of
:data:`THROUGHPUT`, read from the config, so ``--iterations-per-chunk`` and a lowered
``num_minibatches`` show). The task object is built once per row and
shared by all four measurements, and every measurement uses the trainer's
devices (``trainer.devices``: ppo_jax exposes one XLA:CPU host device per
core). With several devices, our measurements run inside ``jax.shard_map``
over a one-axis mesh, each device stepping ``num_envs / num_devices`` envs;
Brax ``pmap``-s over the same number of local devices.

``--memory`` measures what an accelerator must hold instead of throughput: per row the
trainer's chunk is compiled for one device, its envs in one ``jax.vmap`` as on a GPU
(XLA:CPU would group them, ``max_vmap``), for an abstract state, so nothing is allocated
and 65536 MJX humanoids compile on a laptop; ``state_mb``, ``temp_mb``, ``total_mb`` and
``kb_per_env`` are XLA's buffer assignment of that program (``bench_phases.measure_memory``)
and ``trainer_compile_s`` its build+trace+lower+compile time. XLA:GPU fuses differently, so
a GPU's figure differs somewhat; the scaling with the env count is the program's.

The columns of each row are described in docs/BENCHMARKS.md, "What bench.py's columns measure".

Our programs are compiled with explicit output placement when there are several
devices: without it the zero-size leaves of an MJX ``Data`` (``mocap_pos``
``[B, 0, 3]``, ...) come back replicated and the next call, compiled for split
inputs, raises. ``--iterations`` (default 2) counts timed chunks; raw and rollout
time as many env steps, Brax as many epochs.

Brax 0.14.2 calls ``jax.device_put_replicated``, which jax 0.10 removed; a shim
in scripts/brax_adapter.py recreates it (only when missing).

The two trainers differ where Brax offers no matching option (reported, not
hidden): Brax's policy is a tanh-squashed Gaussian (ours clips unless
``squash``) whose std goes through a softplus, its layers start from
lecun-uniform weights (ours orthogonal), Adam's epsilon is optax's default
(ours ``adam_eps``), there is no ``target_kl`` or ``anneal_lr``, truncated
episodes are not bootstrapped, and its auto-reset restores each env's first
state, where ours draws new reset states once per rollout for the envs that used theirs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import ppo_jax  # first: sets XLA_FLAGS (one host device per core) and PJRT_NPROC before a JAX backend starts

# isort: split


import envs
from ppo_jax.config import TrainConfig
from ppo_jax.core.trainer import Trainer, make_train, resolve_devices, run_keys

sys.path.insert(0, str(Path(__file__).parent))  # the modules beside this script, also when it is imported by path
from bench_phases import (  # noqa: E402
    Row,
    measure_memory,
    measure_native_raw,
    measure_raw,
    measure_rollout,
    measure_trainer,
    peak_rss_mb,
)
from bench_table import header, table  # noqa: E402
from brax_adapter import brax_stalls, measure_brax  # noqa: E402

#: The native backend stepped through ``jax.pure_callback`` rather than its XLA FFI call, as a
#: ``--backend`` of its own, so that both are measured back to back in one process.
NATIVE_CALLBACK = "native-callback"

#: The ``throughput`` layout: the training settings of every row unless ``--layout preset``,
#: whatever the task's preset says. It is the layout the backend ratios in docs/BENCHMARKS.md
#: were measured on (what the presets were before they became the published scores'
#: settings): PPO with 32-step unrolls, 4 epochs of 8 minibatches, 64x64 tanh networks,
#: observation normalisation, 10 iterations per compiled chunk, and PPO's defaults for the
#: rest. ``num_envs`` comes from ``--num-envs``; the physics (solver) is the task's own.
THROUGHPUT: dict[str, Any] = dict(
    algo="ppo",
    unroll_length=32,
    num_minibatches=8,
    update_epochs=4,
    iterations_per_chunk=10,
    policy_hidden=(64, 64),
    value_hidden=(64, 64),
    activation="tanh",
    init_log_std=0.0,
    state_dependent_std=False,
    squash=False,
    normalize_observations=True,
    normalize_rewards=False,
    reward_scale=1.0,
    learning_rate=3e-4,
    anneal_lr=False,
    gamma=0.99,
    gae_lambda=0.95,
    normalize_advantages=True,
    clip_eps=0.2,
    clip_value=False,
    vf_coef=0.5,
    ent_coef=0.0,
    max_grad_norm=0.5,
    target_kl=None,
    adam_eps=1e-5,
)

#: ``--layout`` names: a fixed layout's settings, or ``None`` for the task's preset.
LAYOUTS: dict[str, dict[str, Any] | None] = {"throughput": THROUGHPUT, "preset": None, "parallel": None}

# ---------------------------------------------------------------------------- helpers


def solver_name(task: envs.Env) -> str:
    """``solver:iterations:ls_iterations`` of an MJX task, ``-`` for other tasks."""
    if not hasattr(task, "solver"):
        return "-"
    return f"{task.solver}:{task.iterations}:{task.ls_iterations}"


def make_config(
    env: str,
    num_envs: int,
    brax: bool,
    iterations_per_chunk: int | None = None,
    num_devices: int | None = None,
    backend: str = "mjx",
    layout: str = "throughput",
) -> tuple[TrainConfig, str | None]:
    """The config of ``layout`` (a name in :data:`LAYOUTS`), with ``num_minibatches`` lowered
    only if Brax (when ``brax``) could not split it.

    Brax reshapes each device's ``num_envs / num_devices`` unrolls into
    ``num_minibatches`` minibatches, so that count must divide them.
    Returns the config and a note when it was changed.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; known: {sorted(LAYOUTS)}")
    common = dict(num_envs=num_envs, output_dir=None, progress=False, num_devices=num_devices, backend=backend)
    settings = LAYOUTS[layout]
    if settings is None:
        cfg = ppo_jax.preset(env, layout="parallel" if layout == "parallel" else "cpu", **common)
    else:
        cfg = TrainConfig(env=env, **common, **settings)
    if iterations_per_chunk:
        cfg = cfg.replace(iterations_per_chunk=iterations_per_chunk)
    per_device = num_envs // len(resolve_devices(cfg))
    if not brax or per_device % cfg.num_minibatches == 0:
        return cfg, None
    new = max(d for d in range(1, cfg.num_minibatches + 1) if per_device % d == 0)
    note = (
        f"num_minibatches {cfg.num_minibatches} -> {new}: Brax needs it to divide the {per_device} envs of each device"
    )
    return cfg.replace(num_minibatches=new), note


def layout_settings(cfg: TrainConfig) -> dict[str, Any]:
    """The settings of :data:`THROUGHPUT`'s fields as ``cfg`` has them (what a row ran with)."""
    return {name: getattr(cfg, name) for name in THROUGHPUT}


def describe_layout(name: str, settings: dict[str, Any]) -> str:
    """One line: the layout's name and the settings that set its per-iteration work."""
    s = settings
    return (
        f"layout {name}: {s['algo']}, unroll {s['unroll_length']}, {s['update_epochs']} epochs x "
        f"{s['num_minibatches']} minibatches, policy {'x'.join(map(str, s['policy_hidden']))} / value "
        f"{'x'.join(map(str, s['value_hidden']))} {s['activation']}, iterations per chunk {s['iterations_per_chunk']}"
    )


def as_raw_jit(row: Row) -> Row:
    """A :func:`measure_raw` row under the ``raw_jit`` names of the native rows:
    ``raw_steps_per_s`` -> ``raw_jit_steps_per_s``, ``peak_rss_mb_after_raw`` -> ``peak_rss_mb_after_raw_jit``."""
    renamed = {"raw_steps_per_s": "raw_jit_steps_per_s", "raw_compile_s": "raw_jit_compile_s"}
    renamed["peak_rss_mb_after_raw"] = "peak_rss_mb_after_raw_jit"
    if set(row) != set(renamed):
        raise KeyError(f"measure_raw returned {sorted(row)}, expected {sorted(renamed)}")
    return {renamed[k]: v for k, v in row.items()}


# ---------------------------------------------------------------------------- driver

#: The rows measured so far in this process (a native row is compared with the mjx row of its env count).
_ROWS: list[Row] = []


def row_config(
    env: str,
    num_envs: int,
    brax: bool,
    iterations_per_chunk: int | None,
    num_devices: int | None,
    backend: str,
    layout: str,
) -> tuple[TrainConfig, dict[str, Any]]:
    """The row's config and its layout settings, after printing the Brax note (if any) and the layout line."""
    cfg, note = make_config(env, num_envs, brax, iterations_per_chunk, num_devices, backend, layout)
    if note:
        print(f"[{env} {num_envs}] {note}", flush=True)
    settings = layout_settings(cfg)
    print(f"[{env} {num_envs}] {describe_layout(layout, settings)}", flush=True)
    return cfg, settings


def first_columns(
    env: str,
    num_envs: int,
    cfg: TrainConfig,
    task: envs.Env,
    n_dev: int,
    backend: str,
    layout: str,
    settings: dict[str, Any],
    iterations: int,
) -> Row:
    """The row's columns known before any measurement: what ran, on how many devices, with which layout."""
    return {
        "backend": backend,
        "env": env,
        "num_envs": num_envs,
        "num_devices": n_dev,
        "solver": solver_name(task),
        "layout": layout,
        "layout_settings": settings,
        "num_minibatches": cfg.num_minibatches,
        "unroll_length": cfg.unroll_length,
        "update_epochs": cfg.update_epochs,
        "steps_per_chunk": cfg.steps_per_chunk,
        "timed_env_steps": iterations * cfg.steps_per_chunk,
    }


def our_phases(
    trainer: Trainer,
    cfg: TrainConfig,
    task: envs.Env,
    key: Any,
    iterations: int,
    build_s: float,
    native: bool,
    memory: bool,
) -> list[tuple[str, Callable[[], Row]]]:
    """The named measurements of our code, in the order they run (``memory``: only the memory one)."""
    if memory:
        return [("memory", lambda: measure_memory(trainer, build_s))]
    calls = iterations * cfg.iterations_per_chunk  # the env steps of the trainer's timed part
    phases: list[tuple[str, Callable[[], Row]]] = [
        ("raw", lambda: (measure_native_raw if native else measure_raw)(trainer, task, key, calls)),
        ("rollout", lambda: measure_rollout(trainer, task, key, calls)),
        ("trainer", lambda: measure_trainer(trainer, key, iterations, build_s)),
    ]
    if native:
        phases.insert(1, ("raw_jit", lambda: as_raw_jit(measure_raw(trainer, task, key, calls))))
    return phases


def brax_phases(
    row: Row, cfg: TrainConfig, task: envs.Env, n_dev: int, iterations: int, brax: bool, native: bool
) -> list[tuple[str, Callable[[], Row]]]:
    """Brax's measurement as a one-phase list, or none, with why recorded in ``row`` (and printed on a stall)."""
    stall = brax_stalls(task, row["num_envs"] // n_dev) if brax else None
    if brax and not stall:
        return [
            ("brax", lambda: {**measure_brax(cfg, task, n_dev, iterations), "peak_rss_mb_after_brax": peak_rss_mb()})
        ]
    skipped = "native backend (Brax runs on the mjx rows)" if native else stall or "--no-brax or --memory"
    row.update(brax_steps_per_s=None, brax_compile_s=None, brax_skipped=skipped)
    if stall:
        print(f"[{row['env']} {row['num_envs']}] Brax skipped: {stall}", flush=True)
    return []


def add_ratios(row: Row, native: bool) -> None:
    """Adds the ratio columns to a measured throughput row (trainer over raw, native over mjx, ours over Brax)."""
    row["trainer_over_raw"] = row["trainer_steps_per_s"] / row["raw_steps_per_s"]
    env, num_envs = row["env"], row["num_envs"]
    mjx_row = next((r for r in _ROWS if r["backend"] == "mjx" and r["num_envs"] == num_envs and r["env"] == env), None)
    if native and mjx_row:
        row["native_over_mjx_trainer"] = row["trainer_steps_per_s"] / mjx_row["trainer_steps_per_s"]
    brax_rate = row["brax_steps_per_s"]
    row["trainer_over_brax"] = row["trainer_steps_per_s"] / brax_rate if brax_rate else None


def measure(
    env: str,
    num_envs: int,
    iterations: int,
    brax: bool,
    iterations_per_chunk: int | None = None,
    num_devices: int | None = None,
    backend: str = "mjx",
    layout: str = "throughput",
    memory: bool = False,
) -> Row:
    """Every measurement of one backend and env count (``memory``: only
    :func:`bench_phases.measure_memory`, on one device); raises on failure."""
    physics = "native" if backend == NATIVE_CALLBACK else backend
    native = physics == "native"
    brax = brax and not native and not memory
    num_devices = 1 if memory else num_devices
    cfg, settings = row_config(env, num_envs, brax, iterations_per_chunk, num_devices, physics, layout)
    os.environ["PPO_JAX_NATIVE_CALL"] = "callback" if backend == NATIVE_CALLBACK else "ffi"
    task = envs.make(cfg.env, backend=physics, **cfg.env_kwargs)
    t0 = time.perf_counter()
    trainer = make_train(cfg, task, max_vmap=num_envs if memory else None)
    build_s = time.perf_counter() - t0
    n_dev = len(trainer.devices)
    key = run_keys(cfg.seed)[0]  # the init key of the run --seed trains
    row = first_columns(env, num_envs, cfg, task, n_dev, backend, layout, settings, iterations)
    phases = our_phases(trainer, cfg, task, key, iterations, build_s, native, memory)
    phases += brax_phases(row, cfg, task, n_dev, iterations, brax, native)
    for name, run in phases:
        print(f"[{env} {num_envs}] {name} ...", flush=True)
        row.update(run())
    row["peak_rss_mb"] = peak_rss_mb()
    if not memory:
        add_ratios(row, native)
    return row


def parse_args() -> argparse.Namespace:
    """The command line, checked (``--iterations`` at least 1, Brax installed unless ``--no-brax``)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="halfcheetah", help="task name (envs.names())")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024, 4096])
    parser.add_argument(
        "--iterations",
        type=int,
        default=2,
        help="timed trainer chunks (and Brax epochs) per env count; raw and rollout time as many env steps",
    )
    parser.add_argument(
        "--iterations-per-chunk",
        type=int,
        help="training iterations per timed chunk / Brax epoch (default: the layout's; throughput: 10)",
    )
    parser.add_argument(
        "--layout",
        default="throughput",
        choices=sorted(LAYOUTS),
        help="the training settings of every row: 'throughput' (the fixed layout the tables of "
        "docs/BENCHMARKS.md were measured on: unroll 32, 4 epochs x 8 minibatches, 64x64 tanh) or 'preset' "
        "(the task's CPU preset, whose work per iteration is that preset's) or 'parallel' (its thousands-of-envs preset)",
    )
    parser.add_argument("--num-devices", type=int, help="devices to split the batch over (default: the trainer's)")
    parser.add_argument(
        "--backend",
        nargs="+",
        default=["mjx"],
        choices=(*envs.BACKENDS, NATIVE_CALLBACK),
        help=f"physics backends, a row each ({NATIVE_CALLBACK}: native through the Python callback)",
    )
    parser.add_argument("--json", help="write the rows (a list, one object per env count) here")
    parser.add_argument("--no-brax", action="store_true", help="skip Brax's PPO")
    parser.add_argument("--memory", action="store_true", help="compile only: device memory and compile time per row")
    args = parser.parse_args()
    if args.iterations < 1:
        parser.error("--iterations must be >= 1")
    if not args.no_brax and importlib.util.find_spec("brax") is None:
        parser.error("Brax is not installed: pip install -e '.[bench]' (or pass --no-brax)")
    return args


def measure_all(args: argparse.Namespace) -> list[Row]:
    """Every row of the command line, printed (and written to ``--json``) as each env count is done."""
    rows = _ROWS
    for n in args.num_envs:
        for backend in args.backend:
            rows.append(
                measure(
                    args.env,
                    n,
                    args.iterations,
                    not args.no_brax,
                    args.iterations_per_chunk,
                    args.num_devices,
                    backend,
                    args.layout,
                    args.memory,
                )
            )
        print(json.dumps(rows[-1]), flush=True)  # each row as soon as it is measured
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=2)
    return rows


def print_summary(args: argparse.Namespace, rows: list[Row]) -> None:
    """Prints what the rows measure, their layouts and the table of all rows."""
    what = "device memory of one chunk (XLA's buffer assignment)" if args.memory else "env steps/s"
    print(f"\n{args.env}: {what}; peak MB is the process peak RSS so far (it only grows across rows)")
    layouts = {describe_layout(r["layout"], r["layout_settings"]): None for r in rows}  # in order, once each
    print("\n".join(layouts) + ("" if len(layouts) == 1 else " (rows differ: see their layout_settings)"))
    print(table(rows))
    if args.json:
        print(f"wrote {args.json}")


def main() -> None:
    """Measures every env count and backend of the command line and prints the table."""
    args = parse_args()
    print(header(), flush=True)
    rows = measure_all(args)
    print_summary(args, rows)


if __name__ == "__main__":
    main()
