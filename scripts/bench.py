"""Env-step throughput of one task, from the bare batched step to a whole PPO trainer, ours and Brax's.

    python scripts/bench.py --env halfcheetah --num-envs 256 1024 4096 [--backend mjx native] [--json PATH]
        [--iterations N] [--iterations-per-chunk K] [--layout throughput|preset] [--no-brax]

Everything runs in one process. Every row trains one fixed, named layout, whatever
the task's preset says, so that a row measures one thing and stays comparable when a
preset changes: by default ``throughput`` (:data:`THROUGHPUT`, the layout the backend
ratios of docs/BENCHMARKS.md were measured on: PPO, 32-step unrolls, 4 epochs of 8
minibatches, 64x64 tanh networks, observation normalisation, 10 iterations per chunk).
For each ``--num-envs`` value n the config is ``TrainConfig(env=env, num_envs=n,
**THROUGHPUT)`` (no logging, no run directory); ``--layout preset`` takes
``ppo_jax.preset(env, num_envs=n)`` instead, the task's training preset, whose work
per iteration is whatever that preset asks for. ``--iterations-per-chunk K`` sets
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

Columns (rates are env steps per second of wall time, i.e. ``frame_skip``
physics steps each; "steady state" means after compiling and one warm-up call):

- ``backend``: the physics (``--backend``; one row per backend and env count). On
  ``native`` the trainer runs on one device (the ``mujoco.batch`` threads use the
  cores) and Brax is not run (its trainer is measured on the ``mjx`` rows).
- ``layout``: the training layout of the row (``--layout``), its settings in the
  JSON's ``layout_settings`` and in a line printed before the table.
- ``raw_steps_per_s``: on ``native``, a bare host loop over the task's own
  ``mujoco.batch.Batch`` (same model, same threads): ``ctrl`` from uniform random
  actions, ``step(nstep=frame_skip)``, no JAX, no observation, no reward; the
  ceiling of anything built on that engine. ``raw_jit_steps_per_s`` is the
  wrapped step below on the native backend (the callback, observation and reward
  included; ``raw_jit_compile_s``, ``peak_rss_mb_after_raw_jit`` go with it). On
  ``mjx``: the batched task step under ``jit`` in a ``lax.scan`` of
  ``cfg.unroll_length`` steps per call, wrapped exactly as the trainer wraps it
  (``envs.wrap_for_training``: time limit, auto-reset, episode statistics),
  uniform random actions in the action box, no policy. ``raw_compile_s`` is the
  lower+compile time of that program. This is the ceiling for any trainer.
- ``rollout_steps_per_s``: the same scan with actions drawn from our policy
  (``ppo_jax.rollout.make_rollout``: observation normalisation, policy MLP,
  Gaussian sample, log-probability), i.e. the trainer's data collection alone.
- ``trainer_steps_per_s``: ``Trainer.chunk`` (``cfg.iterations_per_chunk``
  full PPO iterations: rollout, GAE, ``update_epochs`` x ``num_minibatches``
  Adam steps, statistics), ``--iterations`` timed chunk calls of
  ``cfg.steps_per_chunk`` env steps each. ``trainer_compile_s`` is the time of
  ``make_train`` (``trainer_build_s``: the task, the networks and a trace of
  ``init`` for the state's shapes) plus the trace+lower+compile time of the
  jitted chunk, so that tracing counts, as it does in Brax's number;
  ``trainer_trace_s``, ``trainer_lower_s`` and ``trainer_xla_compile_s`` split the
  second part into its stages.
- ``cpu_over_wall``: process CPU time / wall time over the timed trainer calls
  (about 1 means one busy core, 2 means two).
- ``brax_steps_per_s``: ``brax.training.agents.ppo.train.train`` on the same task
  (through a small ``brax.envs.base.Env`` adapter, wrapped by Brax's own
  training wrappers) with the same hyperparameters, evaluations off, measured
  over the training epochs after the first; one Brax epoch is
  ``cfg.iterations_per_chunk`` training steps of ``num_envs * unroll_length``
  env steps, i.e. the work of one of our chunks, and ``--iterations`` epochs are
  timed, so both trainers are timed on the same number of env steps.
  ``brax_compile_s`` is the first epoch's time minus a steady epoch's time
  (compile + one epoch of work, minus one epoch of work). Brax is skipped, with
  the reason in ``brax_skipped``, where it would vmap more than the task's
  ``max_vmap`` envs per device in one call: XLA:CPU stalls there (see
  docs/BENCHMARKS.md), so the command would never finish.
- ``native_over_mjx_trainer``: on a native row, its trainer rate over the mjx row of the
  same env count measured earlier in the same run (``--backend mjx native``).
- ``trainer_over_raw`` = trainer / raw (the fraction of the bare env rate the
  trainer keeps); ``trainer_over_brax`` = trainer / brax (above 1: ours is faster).
- ``peak_rss_mb``: the process's peak resident memory so far
  (``getrusage(RUSAGE_SELF).ru_maxrss``), read after the last phase of the row;
  ``peak_rss_mb_after_{raw,raw_jit,rollout,trainer,brax}`` after each phase. It is a
  running maximum over the whole process, so a row also carries what earlier
  rows (and phases) used.
- ``solver``: the MJX constraint solver as ``solver:iterations:ls_iterations``
  (``-`` for pure-JAX tasks).

Our programs are compiled with explicit output placement when there are several
devices: without it the zero-size leaves of an MJX ``Data`` (``mocap_pos``
``[B, 0, 3]``, ...) come back replicated and the next call, compiled for split
inputs, raises. ``--iterations`` (default 2) counts timed chunks; raw and rollout
time as many env steps, Brax as many epochs.

Brax 0.14.2 calls ``jax.device_put_replicated``, which jax 0.10 removed; a shim
below recreates it (only when missing).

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
import contextlib
import functools
import importlib.metadata
import importlib.util
import io
import json
import math
import os
import platform
import resource
import time
from collections.abc import Callable, Sequence
from typing import Any

import ppo_jax  # first: sets XLA_FLAGS (one host device per core) and PJRT_NPROC before a JAX backend starts

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import envs
from ppo_jax.config import TrainConfig
from ppo_jax.networks import ACTIVATIONS
from ppo_jax.rollout import make_rollout
from ppo_jax.trainer import AXIS, Trainer, TrainState, make_train, resolve_devices

Row = dict[str, Any]
Compiled = jax.stages.Compiled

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
LAYOUTS: dict[str, dict[str, Any] | None] = {"throughput": THROUGHPUT, "preset": None}

# ---------------------------------------------------------------------------- helpers


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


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
    cfg = ppo_jax.preset(env, **common) if settings is None else TrainConfig(env=env, **common, **settings)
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


def fresh_state(trainer: Trainer, key: jax.Array) -> TrainState:
    """A new train state laid out on the trainer's devices (env state split along the env axis)."""
    return trainer.place(jax.jit(trainer.init)(key))


def over_devices(trainer: Trainer, fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn(env_state, key, *replicated) -> (env_state, key, scalar)`` run on every device
    of ``trainer`` on its slice of the env batch (``shard_map``), or as is on one device.
    Each device folds its index into the key, so the devices draw different actions."""
    if len(trainer.devices) == 1:
        return fn
    split, whole = PartitionSpec(AXIS), PartitionSpec()

    def local(env_state: Any, key: jax.Array, *args: Any) -> tuple[Any, jax.Array, jax.Array]:
        env_state, _, out = fn(env_state, jax.random.fold_in(key, jax.lax.axis_index(AXIS)), *args)
        return env_state, key, jax.lax.psum(out, AXIS)

    def wrapped(env_state: Any, key: jax.Array, *args: Any) -> Any:
        in_specs = (split, whole) + (whole,) * len(args)
        return jax.shard_map(
            local,
            mesh=trainer.mesh,
            in_specs=in_specs,
            out_specs=(split, whole, whole),
            check_vma=False,  # MJX's solver: lax.cond branches of differing varying-axis types
        )(env_state, key, *args)

    return wrapped


def compile_timed(trainer: Trainer, fn: Callable[..., Any], env_state: Any, *args: Any) -> tuple[Compiled, float]:
    """``jax.jit(fn, donate_argnums=0)`` lowered and compiled for ``(env_state, *args)``, and the
    seconds it took; ``fn`` returns ``(env_state, key, scalar)`` (see :func:`over_devices`).

    With several devices the outputs' placement is given explicitly: otherwise the zero-size
    leaves of an MJX ``Data`` (e.g. ``mocap_pos`` of shape ``[B, 0, 3]``) come back replicated
    and the next call, compiled for split inputs, refuses them.
    """
    options: dict[str, Any] = {"donate_argnums": 0}
    if len(trainer.devices) > 1:
        mesh = trainer.mesh
        split = jax.tree.map(lambda _: NamedSharding(mesh, PartitionSpec(AXIS)), env_state)
        whole = NamedSharding(mesh, PartitionSpec())
        options["out_shardings"] = (split, whole, whole)
    t0 = time.perf_counter()
    compiled = jax.jit(over_devices(trainer, fn), **options).lower(env_state, *args).compile()
    return compiled, time.perf_counter() - t0


def time_scan(compiled: Compiled, env_state: Any, args: tuple[Any, ...], calls: int) -> tuple[Any, float]:
    """One warm-up call, then ``calls`` timed calls; returns the env state and the seconds."""
    env_state, key, out = compiled(env_state, *args)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(calls):
        env_state, key, out = compiled(env_state, key, *args[1:])
    jax.block_until_ready((env_state, out))
    return env_state, time.perf_counter() - t0


def local_env(trainer: Trainer, task: envs.Env) -> Any:
    """The wrapped env of one device: ``num_envs / num_devices`` environments."""
    cfg = trainer.config
    return envs.wrap_for_training(task, cfg.num_envs // len(trainer.devices), cfg.episode_length)


def measure_raw(trainer: Trainer, task: envs.Env, key: jax.Array, calls: int) -> Row:
    """The wrapped batched step with uniform random actions, ``unroll_length`` steps per call."""
    cfg, env = trainer.config, local_env(trainer, task)
    low, high = jnp.asarray(task.action_low), jnp.asarray(task.action_high)

    def scan(env_state: Any, key: jax.Array) -> tuple[Any, jax.Array, jax.Array]:
        def body(s: Any, k: jax.Array) -> tuple[Any, jax.Array]:
            a = jax.random.uniform(k, (env.num_envs, task.action_size), minval=low, maxval=high)
            s = env.step(s, a)
            return s, s.reward.sum()

        key, sub = jax.random.split(key)
        env_state = env.refresh(env_state)  # as the rollout does: reset states once per unroll
        env_state, rewards = jax.lax.scan(body, env_state, jax.random.split(sub, cfg.unroll_length))
        return env_state, key, rewards.sum()

    env_state = fresh_state(trainer, key).env_state
    compiled, compile_s = compile_timed(trainer, scan, env_state, key)
    _, wall = time_scan(compiled, env_state, (key,), calls)
    return {
        "raw_steps_per_s": calls * cfg.batch_size / wall,
        "raw_compile_s": compile_s,
        "peak_rss_mb_after_raw": peak_rss_mb(),
    }


def measure_native_raw(trainer: Trainer, task: envs.Env, key: jax.Array, calls: int) -> Row:
    """The bare host loop over the native task's own ``mujoco.batch.Batch`` (see ``raw_steps_per_s``)."""
    cfg, physics = trainer.config, task.unwrapped.physics
    n = cfg.num_envs
    rows, _ = fresh_state(trainer, key).env_state.inner.inner.inner.physics.numbers()
    rng = np.random.default_rng(cfg.seed)
    low, high = task.action_low.astype(np.float64), task.action_high.astype(np.float64)
    actions = rng.uniform(low, high, (cfg.unroll_length, n, task.action_size))
    steps = calls * cfg.unroll_length
    with physics.batch(n) as b:
        b.state[:] = rows
        b.ctrl[:] = actions[0]
        b.step(nstep=task.frame_skip)  # warm-up
        t0 = time.perf_counter()
        for t in range(steps):
            b.ctrl[:] = actions[t % cfg.unroll_length]
            b.step(nstep=task.frame_skip)
        wall = time.perf_counter() - t0
    return {"raw_steps_per_s": steps * n / wall, "raw_compile_s": 0.0, "peak_rss_mb_after_raw": peak_rss_mb()}


def measure_rollout(trainer: Trainer, task: envs.Env, key: jax.Array, calls: int) -> Row:
    """The trainer's data collection alone: ``make_rollout`` with our policy choosing actions."""
    cfg = trainer.config
    rollout = make_rollout(local_env(trainer, task), trainer.networks, cfg.unroll_length, cfg.normalize_observations)

    def scan(env_state: Any, key: jax.Array, policy: Any, stats: Any) -> tuple[Any, jax.Array, jax.Array]:
        key, sub = jax.random.split(key)
        env_state, tr, sums = rollout(policy, stats, env_state, sub)
        # A checksum of everything the trainer uses, so that no part of the rollout is dropped.
        checksum = sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves((tr, sums)))
        return env_state, key, checksum

    state = fresh_state(trainer, key)
    args = (key, state.params["policy"], state.obs_stats)
    compiled, compile_s = compile_timed(trainer, scan, state.env_state, *args)
    _, wall = time_scan(compiled, state.env_state, args, calls)
    return {
        "rollout_steps_per_s": calls * cfg.batch_size / wall,
        "rollout_compile_s": compile_s,
        "peak_rss_mb_after_rollout": peak_rss_mb(),
    }


def measure_trainer(trainer: Trainer, key: jax.Array, chunks: int, build_s: float) -> Row:
    """Compile the chunk, one warm-up chunk, then ``chunks`` timed chunks (``build_s``:
    the seconds ``make_train`` took to build ``trainer``)."""
    state = fresh_state(trainer, key)
    t0 = time.perf_counter()
    traced = trainer.trace_chunk(state)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    chunk = lowered.compile()
    compile_s = time.perf_counter() - t0
    stages = {"trainer_trace_s": t1 - t0, "trainer_lower_s": t2 - t1, "trainer_xla_compile_s": time.perf_counter() - t2}
    state, metrics = chunk(state)
    jax.block_until_ready((state, metrics))
    cpu0, t0 = time.process_time(), time.perf_counter()
    for _ in range(chunks):
        state, metrics = chunk(state)
    jax.block_until_ready((state, metrics))
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    return {
        "trainer_steps_per_s": chunks * trainer.config.steps_per_chunk / wall,
        "trainer_compile_s": build_s + compile_s,
        "trainer_build_s": build_s,
        **stages,
        "cpu_over_wall": cpu / wall,
        "peak_rss_mb_after_trainer": peak_rss_mb(),
    }


# ---------------------------------------------------------------------------- Brax side


def install_device_put_shims(axis_name: str) -> None:
    """Recreates ``jax.device_put_replicated`` / ``jax.device_put_sharded`` (removed in
    jax 0.10, still called by brax 0.14.2) where they are missing.

    Both return arrays with a leading device axis, one slice per device, laid out by a
    ``NamedSharding`` over a one-axis mesh of ``devices``, as the originals did. The mesh
    axis is called ``axis_name``: jax 0.10's ``pmap`` lays its inputs and outputs out over
    a mesh whose axis is the pmap's ``axis_name``, and an input laid out over an equivalent
    mesh under another name makes it compile its program a second time (on the second
    Brax epoch, which would then be counted as a steady-state epoch).
    """

    def sharding(devices: Sequence[Any]) -> NamedSharding:
        return NamedSharding(Mesh(np.array(list(devices)), (axis_name,)), PartitionSpec(axis_name))

    def device_put_sharded(shards: Sequence[Any], devices: Sequence[Any]) -> Any:
        if len(shards) != len(devices):
            raise ValueError(f"{len(shards)} shards for {len(devices)} devices")
        where = sharding(devices)
        return jax.tree.map(lambda *xs: jax.device_put(jnp.stack(xs), where), *shards)

    def device_put_replicated(x: Any, devices: Sequence[Any]) -> Any:
        where, n = sharding(devices), len(devices)
        return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * n), where), x)

    if not hasattr(jax, "device_put_sharded"):
        jax.device_put_sharded = device_put_sharded
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = device_put_replicated


def brax_env(task: envs.Env) -> Any:
    """``task`` behind Brax's ``Env`` interface (unbatched; Brax adds its own wrappers).

    ``pipeline_state`` holds our task's ``State``; Brax's policy acts in ``[-1, 1]``
    (tanh), which is mapped affinely onto the task's action box.
    """
    from brax.envs.base import Env as BraxEnv
    from brax.envs.base import State as BraxState

    low, high = jnp.asarray(task.action_low), jnp.asarray(task.action_high)

    def to_brax(inner: envs.State, info: dict[str, Any]) -> BraxState:
        return BraxState(
            pipeline_state=inner,
            obs=inner.obs,
            reward=inner.reward,
            done=inner.terminated.astype(jnp.float32),
            metrics=dict(inner.metrics),
            info=info,
        )

    class TaskAsBraxEnv(BraxEnv):
        def reset(self, rng: jax.Array) -> BraxState:
            return to_brax(task.reset(rng), {})

        def step(self, state: BraxState, action: jax.Array) -> BraxState:
            action = low + (action + 1.0) * 0.5 * (high - low)
            # Brax's wrappers keep their bookkeeping (steps, truncation, ...) in info: pass it on.
            return to_brax(task.step(state.pipeline_state, action), state.info)

        @property
        def observation_size(self) -> int:
            return task.observation_size

        @property
        def action_size(self) -> int:
            return task.action_size

        @property
        def backend(self) -> str:
            return "mjx" if hasattr(task, "mjx_model") else "jax"

    return TaskAsBraxEnv()


def brax_stalls(task: envs.Env, per_device: int) -> str | None:
    """Why Brax's PPO would stall at ``per_device`` envs per device, or ``None``.

    Brax vmaps all of a device's environments in one call. From about the task's
    ``max_vmap`` (``envs.mujoco.MujocoEnv.max_vmap``) environments per call, MJX's
    batched LAPACK Cholesky waits forever on XLA:CPU's busy thread pool (see
    docs/BENCHMARKS.md); ours steps such batches in groups, Brax cannot.
    """
    limit = getattr(task.unwrapped, "max_vmap", None)
    if limit is None or per_device <= limit:
        return None
    return f"{per_device} envs per device in one vmap, above the task's max_vmap {limit}, stall XLA:CPU"


def measure_brax(cfg: TrainConfig, task: envs.Env, n_devices: int, epochs: int) -> Row:
    """Brax's PPO with ``cfg``'s hyperparameters; ``epochs`` timed epochs after a first (compiling) one."""
    with contextlib.redirect_stdout(io.StringIO()):  # MJX's "Failed to import warp" notice
        from brax.training.agents.ppo import networks as brax_networks
        from brax.training.agents.ppo import train as brax_ppo

    install_device_put_shims(getattr(brax_ppo, "_PMAP_AXIS_NAME", "i"))  # the axis name of Brax's pmaps

    steps_per_training_step = cfg.num_envs * cfg.unroll_length
    steps_per_epoch = cfg.iterations_per_chunk * steps_per_training_step  # = cfg.steps_per_chunk
    # (1 + epochs) epochs in all; Brax runs num_evals - 1 epochs when evaluations are off.
    num_timesteps = (1 + epochs) * steps_per_epoch
    marks: list[tuple[int, float, float]] = []  # (env steps, Brax's cumulative training walltime, CPU time)

    def progress(step: int, metrics: dict[str, Any]) -> None:
        marks.append((int(step), float(metrics["training/walltime"]), time.process_time()))

    network_factory = functools.partial(
        brax_networks.make_ppo_networks,
        policy_hidden_layer_sizes=cfg.policy_hidden,
        value_hidden_layer_sizes=cfg.value_hidden,
        activation=ACTIVATIONS[cfg.activation],
        state_dependent_std=cfg.state_dependent_std,
    )
    t0 = time.perf_counter()
    brax_ppo.train(
        environment=brax_env(task),
        num_timesteps=num_timesteps,
        max_devices_per_host=n_devices,
        wrap_env=True,
        num_envs=cfg.num_envs,
        episode_length=cfg.episode_length or task.episode_length,
        learning_rate=cfg.learning_rate,
        entropy_cost=cfg.ent_coef,
        discounting=cfg.gamma,
        unroll_length=cfg.unroll_length,
        batch_size=cfg.num_envs // cfg.num_minibatches,
        num_minibatches=cfg.num_minibatches,
        num_updates_per_batch=cfg.update_epochs,
        normalize_observations=cfg.normalize_observations,
        reward_scaling=cfg.reward_scale,
        clipping_epsilon=cfg.clip_eps,
        gae_lambda=cfg.gae_lambda,
        max_grad_norm=cfg.max_grad_norm,
        normalize_advantage=cfg.normalize_advantages,
        vf_loss_coefficient=cfg.vf_coef,
        network_factory=network_factory,
        seed=cfg.seed,
        num_evals=epochs + 2,
        run_evals=False,
        num_eval_envs=1,  # Brax still builds (and compiles a reset for) its evaluator
        progress_fn=progress,
    )
    total_s = time.perf_counter() - t0
    if len(marks) != epochs + 1 or marks[-1][0] != num_timesteps:
        raise RuntimeError(f"Brax reported {marks} (step, walltime, cpu); expected {epochs + 1} epochs")
    first_s = marks[0][1]
    steady_s = marks[-1][1] - first_s
    steady_steps = marks[-1][0] - marks[0][0]
    return {
        "brax_steps_per_s": steady_steps / steady_s,
        # The first epoch compiles the pmapped epoch and then runs it: subtract one steady epoch.
        "brax_compile_s": first_s - steady_s / epochs,
        "brax_cpu_over_wall": (marks[-1][2] - marks[0][2]) / steady_s,
        "brax_total_s": total_s,
        "peak_rss_mb_after_brax": peak_rss_mb(),
    }


# ---------------------------------------------------------------------------- driver

#: The rows measured so far in this process (a native row is compared with the mjx row of its env count).
_ROWS: list[Row] = []


def measure(
    env: str,
    num_envs: int,
    iterations: int,
    brax: bool,
    iterations_per_chunk: int | None = None,
    num_devices: int | None = None,
    backend: str = "mjx",
    layout: str = "throughput",
) -> Row:
    """Every measurement of one backend and env count; raises on failure."""
    native = backend == "native"
    brax = brax and not native
    cfg, note = make_config(env, num_envs, brax, iterations_per_chunk, num_devices, backend, layout)
    if note:
        print(f"[{env} {num_envs}] {note}", flush=True)
    settings = layout_settings(cfg)
    print(f"[{env} {num_envs}] {describe_layout(layout, settings)}", flush=True)
    task = envs.make(cfg.env, backend=backend, **cfg.env_kwargs)
    t0 = time.perf_counter()
    trainer = make_train(cfg, task)
    build_s = time.perf_counter() - t0
    n_dev = len(trainer.devices)
    key = jax.random.PRNGKey(cfg.seed)
    calls = iterations * cfg.iterations_per_chunk  # the env steps of the trainer's timed part
    row: Row = {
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
    phases: list[tuple[str, Callable[[], Row]]] = [
        ("raw", lambda: (measure_native_raw if native else measure_raw)(trainer, task, key, calls)),
        ("rollout", lambda: measure_rollout(trainer, task, key, calls)),
        ("trainer", lambda: measure_trainer(trainer, key, iterations, build_s)),
    ]
    if native:
        phases.insert(1, ("raw_jit", lambda: as_raw_jit(measure_raw(trainer, task, key, calls))))
    stall = brax_stalls(task, num_envs // n_dev) if brax else None
    if brax and not stall:
        phases.append(("brax", lambda: measure_brax(cfg, task, n_dev, iterations)))
    else:
        skipped = "native backend (Brax runs on the mjx rows)" if native else stall or "--no-brax"
        row.update(brax_steps_per_s=None, brax_compile_s=None, brax_skipped=skipped)
        if stall:
            print(f"[{env} {num_envs}] Brax skipped: {stall}", flush=True)
    for name, run in phases:
        print(f"[{env} {num_envs}] {name} ...", flush=True)
        row.update(run())
    row["peak_rss_mb"] = peak_rss_mb()
    row["trainer_over_raw"] = row["trainer_steps_per_s"] / row["raw_steps_per_s"]
    mjx_row = next((r for r in _ROWS if r["backend"] == "mjx" and r["num_envs"] == num_envs and r["env"] == env), None)
    if native and mjx_row:
        row["native_over_mjx_trainer"] = row["trainer_steps_per_s"] / mjx_row["trainer_steps_per_s"]
    brax_rate = row["brax_steps_per_s"]
    row["trainer_over_brax"] = row["trainer_steps_per_s"] / brax_rate if brax_rate else None
    return row


def header() -> str:
    """Machine, library versions and devices."""
    try:
        brax_version = importlib.metadata.version("brax")
    except importlib.metadata.PackageNotFoundError:
        brax_version = "not installed"
    devices = jax.devices()
    return (
        f"{platform.node()} ({os.cpu_count()} CPUs), jax {jax.__version__}, brax {brax_version}, "
        f"{len(devices)} {devices[0].platform} devices {[str(d) for d in devices]}"
    )


COLUMNS: tuple[tuple[str, str, str], ...] = (
    # (key, title, format)
    ("backend", "backend", "s"),
    ("layout", "layout", "s"),
    ("num_envs", "envs", "d"),
    ("num_devices", "dev", "d"),
    ("solver", "solver", "s"),
    ("raw_steps_per_s", "raw/s", ",.0f"),
    ("raw_jit_steps_per_s", "raw jit/s", ",.0f"),
    ("rollout_steps_per_s", "rollout/s", ",.0f"),
    ("trainer_steps_per_s", "trainer/s", ",.0f"),
    ("brax_steps_per_s", "brax/s", ",.0f"),
    ("trainer_over_raw", "tr/raw", ".2f"),
    ("trainer_over_brax", "tr/brax", ".2f"),
    ("native_over_mjx_trainer", "nat/mjx", ".2f"),
    ("raw_compile_s", "raw c.s", ".1f"),
    ("trainer_compile_s", "tr c.s", ".1f"),
    ("brax_compile_s", "brax c.s", ".1f"),
    ("cpu_over_wall", "cpu/wall", ".2f"),
    ("peak_rss_mb", "peak MB", ",.0f"),
)


def cell(value: Any, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, fmt)


def table(rows: Sequence[Row]) -> str:
    """One line per env count; missing values as ``-``."""
    cells = [[title for _, title, _ in COLUMNS]] + [[cell(r.get(k), f) for k, _, f in COLUMNS] for r in rows]
    widths = [max(len(line[i]) for line in cells) for i in range(len(COLUMNS))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(line, widths, strict=True)) for line in cells]
    return "\n".join(lines)


def main() -> None:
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
        "(the task's training preset, whose work per iteration is that preset's)",
    )
    parser.add_argument("--num-devices", type=int, help="devices to split the batch over (default: the trainer's)")
    parser.add_argument(
        "--backend", nargs="+", default=["mjx"], choices=envs.BACKENDS, help="physics backends, a row each"
    )
    parser.add_argument("--json", help="write the rows (a list, one object per env count) here")
    parser.add_argument("--no-brax", action="store_true", help="skip Brax's PPO")
    args = parser.parse_args()
    if args.iterations < 1:
        parser.error("--iterations must be >= 1")
    if not args.no_brax and importlib.util.find_spec("brax") is None:
        parser.error("Brax is not installed: pip install -e '.[bench]' (or pass --no-brax)")

    print(header(), flush=True)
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
                )
            )
        print(json.dumps(rows[-1]), flush=True)  # each row as soon as it is measured
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=2)
    print(f"\n{args.env}: env steps/s; peak MB is the process peak RSS so far (it only grows across rows)")
    layouts = {describe_layout(r["layout"], r["layout_settings"]): None for r in rows}  # in order, once each
    print("\n".join(layouts) + ("" if len(layouts) == 1 else " (rows differ: see their layout_settings)"))
    print(table(rows))
    if args.json:
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
