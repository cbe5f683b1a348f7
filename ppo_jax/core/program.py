"""The compiled program of K >= 1 runs of one config: :func:`build` is the one place it is
assembled, for a run (K = 1: its env batch split over devices) and for a sweep (K runs
stacked along a leading axis, spread over devices and vmapped). The host loop
(:mod:`ppo_jax.host.loop`) drives it the same way for both; docs/ARCHITECTURE.md has why.
"""

from __future__ import annotations

import dataclasses
import operator
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

import envs
from envs.wrappers import largest_divisor
from ppo_jax import algos
from ppo_jax.config import TrainConfig
from ppo_jax.core.evaluator import EvalEpisodes, make_evaluator
from ppo_jax.core.trainer import AXIS, Trainer, TrainState, device_mesh, make_train, resolve_devices

Metrics = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class Compiled:
    """A program compiled for its state: ``chunk(state) -> (state, metrics)`` (donates its
    input), ``evaluate(state)`` (each run's episodes, on the host) and what to log."""

    chunk: Callable[[TrainState], tuple[TrainState, Any]]
    evaluate: Callable[[TrainState], list[EvalEpisodes]]
    message: str


def to_host(tree: Any) -> Any:
    """``tree`` with every array that spans several processes gathered whole into a numpy
    array on this process (fully addressable arrays are left as they are)."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    def local(x: Any) -> Any:
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if x.is_fully_replicated:
                return np.asarray(x.addressable_data(0))
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return x

    return jax.tree.map(local, tree)


def over_runs(fn: Callable[..., Any], n: int, group: int) -> Callable[..., Any]:
    """``fn`` over the leading (run) axis of its arguments: ``vmap`` in groups of ``group``."""
    if group == n:
        return jax.vmap(fn)

    def mapped(*args: Any) -> Any:
        split = lambda x: x.reshape((n // group, group) + x.shape[1:])  # noqa: E731
        out = jax.lax.map(lambda a: jax.vmap(fn)(*a), jax.tree.map(split, args))
        return jax.tree.map(lambda x: x.reshape((n,) + x.shape[2:]), out)

    return mapped


def stack(trees: Sequence[Any]) -> Any:
    """The trees stacked along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


@dataclasses.dataclass(frozen=True)
class Program:
    """The training program of ``k`` runs sharing ``trainer``'s sizes (:func:`build`).

    With ``k == 1`` the state is one run's; with more, every leaf has a leading run axis,
    ``group`` runs vmapped together on each of :attr:`devices` (more are ``lax.map``-ped)."""

    trainer: Trainer  # of one run
    k: int
    devices: tuple[Any, ...]
    group: int
    chunk: Any  # jitted, state donated
    evaluate: Any  # jitted: (policy params, obs stats, key(s)) -> EvalEpisodes
    physics: str = ""  # how the native backend calls MuJoCo, and why (empty for other physics)

    @property
    def devices_per_run(self) -> int:
        """The devices one run's env batch is split over (recorded in its checkpoints)."""
        return len(self.devices) if self.k == 1 else 1

    def place(self, tree: Any) -> Any:
        """``tree`` (a state of the program, or a leaf stacked over runs) on :attr:`devices`."""
        if self.k == 1:
            return self.trainer.place(tree)
        if len(self.devices) == 1:
            return jax.device_put(tree, self.devices[0])
        split = NamedSharding(device_mesh(self.devices), PartitionSpec(AXIS))
        return jax.jit(lambda t: t, out_shardings=jax.tree.map(lambda _: split, tree))(tree)

    def assemble(self, states: Sequence[TrainState], configs: Sequence[TrainConfig]) -> TrainState:
        """The program's state from each run's own, with each config's traced settings, placed.
        (One init per run, not a vmap of it: the orthogonal initialisers' QR under vmap is
        jaxlib's batched LAPACK, which can hang on several host devices.)"""
        hparams = [type(s.hparams).from_config(c) for s, c in zip(states, configs, strict=True)]
        if self.k == 1:
            return self.place(states[0].replace(hparams=hparams[0]))
        return self.place(stack(states).replace(hparams=stack(hparams)))

    def run_metrics(self, metrics: Metrics, i: int) -> Metrics:
        """Run ``i``'s metrics of a chunk (``[iterations_per_chunk]`` each)."""
        return metrics if self.k == 1 else {name: v[i] for name, v in metrics.items()}

    def run_states(self, state: TrainState) -> list[TrainState]:
        """Each run's state as it lies on the devices (what its checkpoint saves)."""
        if self.k == 1:
            return [state]
        return [jax.tree.map(operator.itemgetter(i), state) for i in range(self.k)]

    def host_states(self, state: TrainState) -> list[TrainState]:
        """Each run's state, whole on this process."""
        if self.k == 1:
            return [to_host(state)]
        host = jax.device_get(state)  # a sweep runs in one process
        return [jax.tree.map(operator.itemgetter(i), host) for i in range(self.k)]

    def compile(self, state: TrainState, eval_keys: Sequence[jax.Array]) -> Compiled:
        """The chunk and evaluator compiled for ``state``; ``eval_keys``: each run's evaluation key."""
        t0 = time.perf_counter()
        chunk = self.chunk.lower(state).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        keys = eval_keys[0] if self.k == 1 else self.place(jnp.stack(list(eval_keys)))
        evaluate = self.evaluate.lower(state.policy_params, state.obs_stats, keys).compile()
        split = jax.random.split if self.k == 1 else jax.jit(jax.vmap(jax.random.split))

        def evaluate_runs(state: TrainState) -> list[EvalEpisodes]:
            nonlocal keys
            both = split(keys)
            if self.k == 1:
                keys, now = both
            else:
                keys, now = self.place(both[:, 0]), self.place(both[:, 1])
            episodes = jax.device_get(evaluate(state.policy_params, state.obs_stats, now))
            if self.k == 1:
                return [episodes]
            return [jax.tree.map(operator.itemgetter(i), episodes) for i in range(self.k)]

        return Compiled(chunk, evaluate_runs, self._message(compile_s, time.perf_counter() - t0))

    def _message(self, chunk_s: float, eval_s: float) -> str:
        cfg, n_dev = self.trainer.config, len(self.devices)
        physics = f"; native physics: {self.physics}" if self.physics else ""
        if self.k > 1:
            return (
                f"{self.k} runs of {cfg.env} ({cfg.algo}): compiled in {chunk_s:.1f}s ({cfg.num_envs} envs x "
                f"{cfg.unroll_length} steps per run, {n_dev} device(s), runs vmapped {self.group} at a time{physics})"
            )
        return (
            f"{cfg.env} ({cfg.algo}): compiled the training chunk in {chunk_s:.1f}s and the evaluator in "
            f"{eval_s:.1f}s ({cfg.num_envs} envs x {cfg.unroll_length} steps, "
            f"{cfg.iterations_per_chunk} iterations per chunk"
            f"{f', on {n_dev} devices' if n_dev > 1 else ''}"
            f"{f' of {jax.process_count()} processes' if jax.process_count() > 1 else ''}{physics})"
        )


def _physics_of(task: Any) -> str:
    """How a native task's physics is called, and why; empty for other physics."""
    physics = getattr(task, "physics", None)
    if getattr(physics, "call", None) is None:
        return ""
    return physics.call_why if physics.call == "ffi" else f"a Python callback ({physics.call_why})"


def build(cfg: TrainConfig, k: int = 1, configs: Sequence[TrainConfig] = ()) -> Program:
    """The program of ``k`` runs of ``cfg``'s sizes (``configs``: the runs' own configs, whose
    settings that shape the program the algorithm reconciles, ``program_config``).

    One run splits its env batch over ``cfg.num_devices`` devices; K > 1 runs each step their
    whole batch on one device, spread over as many devices as divide K, and the envs of all
    runs on one device count against the task's ``max_vmap``."""
    cfg = algos.get(cfg.algo).program_config(cfg, configs or [cfg])
    task = envs.make(cfg.env, backend=cfg.backend, **cfg.env_kwargs)
    devices = resolve_devices(cfg, runs=k)
    if k == 1:
        trainer = make_train(cfg, task=task, devices=devices)
        play = make_evaluator(task, trainer.networks, cfg.num_eval_envs, cfg.episode_length)
        return Program(trainer, 1, devices, 1, trainer.jit_chunk(), jax.jit(play), _physics_of(task))
    local = k // len(devices)
    limit = getattr(task, "max_vmap", None)
    group = local if limit is None else largest_divisor(local, limit)
    inner = None if limit is None else max(1, limit // group)
    trainer = make_train(cfg.replace(num_devices=1), task=task, max_vmap=inner, devices=devices[:1])
    play = make_evaluator(task, trainer.networks, cfg.num_eval_envs, cfg.episode_length, inner)
    chunk, evaluate = over_runs(trainer.chunk, local, group), over_runs(play, local, group)
    if len(devices) > 1:
        mesh, split = device_mesh(devices), PartitionSpec(AXIS)
        chunk = jax.shard_map(chunk, mesh=mesh, in_specs=(split,), out_specs=(split, split), check_vma=False)
        evaluate = jax.shard_map(evaluate, mesh=mesh, in_specs=(split, split, split), out_specs=split, check_vma=False)
    return Program(trainer, k, devices, group, jax.jit(chunk, donate_argnums=0), jax.jit(evaluate), _physics_of(task))
