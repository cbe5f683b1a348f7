"""The measurements of one scripts/bench.py row on our side: the bare batched step (``raw``),
the native engine's own loop, the rollout and the whole trainer (bench.py's docstring says
what each column means). Each ``measure_*`` returns its columns as a dict.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from typing import Any

import ppo_jax  # noqa: F401  (first: one XLA:CPU host device per core, before a JAX backend starts)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

import envs
from ppo_jax.core.rollout import make_rollout
from ppo_jax.core.trainer import AXIS, Trainer, TrainState

Row = dict[str, Any]
Compiled = jax.stages.Compiled


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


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
    rollout = make_rollout(local_env(trainer, task), trainer.networks, cfg.unroll_length)

    def scan(env_state: Any, key: jax.Array, policy: Any, stats: Any) -> tuple[Any, jax.Array, jax.Array]:
        key, sub = jax.random.split(key)
        env_state, tr, sums = rollout(policy, stats, env_state, sub)
        # A checksum of everything the trainer uses, so that no part of the rollout is dropped.
        checksum = sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves((tr, sums)))
        return env_state, key, checksum

    state = fresh_state(trainer, key)
    args = (key, state.policy_params, state.obs_stats)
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


def measure_memory(trainer: Trainer, build_s: float) -> Row:
    """Compile the chunk for an abstract state (nothing is allocated or run) and read XLA's
    buffer assignment (``Compiled.memory_analysis()``): ``state_mb`` is the train state the
    device holds between calls (MJX data, parameters, optimiser: the bytes of its leaves),
    ``temp_mb`` the chunk's temporaries (the rollout's transitions, activations, gradients,
    the solver's work), ``total_mb`` their sum plus the outputs not written over the donated
    state, and ``kb_per_env`` that total per environment."""
    state = trainer.state_shape
    t0 = time.perf_counter()
    compiled = trainer.trace_chunk(state).lower().compile()
    compile_s = time.perf_counter() - t0
    m = compiled.memory_analysis()
    state_bytes = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(state))
    total = state_bytes + m.temp_size_in_bytes + max(0, m.output_size_in_bytes - m.alias_size_in_bytes)
    mib = 2.0**20
    return {
        "trainer_compile_s": build_s + compile_s,
        "state_mb": state_bytes / mib,
        "temp_mb": m.temp_size_in_bytes / mib,
        "total_mb": total / mib,
        "kb_per_env": total / 1024 / trainer.config.num_envs,
        "peak_rss_mb_after_memory": peak_rss_mb(),
    }
