"""Brax's PPO on one of our tasks: the adapter that scripts/bench.py and scripts/time_to_result.py share.

- :func:`brax_env`: a task of ``envs`` behind Brax's ``brax.envs.base.Env`` interface.
- :func:`install_device_put_shims`: brax 0.14.2 calls ``jax.device_put_replicated`` and
  ``jax.device_put_sharded``, which jax 0.10 removed; recreated where missing.
- :func:`brax_stalls`: where Brax's PPO would stall XLA:CPU (too many envs in one vmap).
- :func:`measure_brax`: the throughput of Brax's PPO with a ``TrainConfig``'s hyperparameters
  (the ``brax_*`` columns of scripts/bench.py).

Brax itself is imported only inside these functions, so importing this module needs no Brax.
"""

from __future__ import annotations

import contextlib
import functools
import io
import time
from collections.abc import Sequence
from typing import Any

import ppo_jax  # noqa: F401  (first: one XLA:CPU host device per core, before a JAX backend starts)

# isort: split

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import envs
from ppo_jax.config import TrainConfig
from ppo_jax.core.networks import ACTIVATIONS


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


def brax_network_factory(cfg: TrainConfig, brax_networks: Any) -> Any:
    """Brax's PPO network factory with ``cfg``'s layer sizes, activation and std parameterisation."""
    return functools.partial(
        brax_networks.make_ppo_networks,
        policy_hidden_layer_sizes=cfg.policy_hidden,
        value_hidden_layer_sizes=cfg.value_hidden,
        activation=ACTIVATIONS[cfg.activation],
        state_dependent_std=cfg.state_dependent_std,
    )


def brax_train_kwargs(
    cfg: TrainConfig,
    task: envs.Env,
    n_devices: int,
    epochs: int,
    num_timesteps: int,
    network_factory: Any,
    progress: Any,
) -> dict[str, Any]:
    """The arguments of ``brax.training.agents.ppo.train.train`` for ``cfg``'s hyperparameters, evaluations off."""
    return dict(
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


def brax_rates(
    marks: list[tuple[int, float, float]], epochs: int, num_timesteps: int, total_s: float
) -> dict[str, Any]:
    """The ``brax_*`` columns from Brax's progress marks (env steps, training walltime, CPU time) per epoch."""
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
    }


def measure_brax(cfg: TrainConfig, task: envs.Env, n_devices: int, epochs: int) -> dict[str, Any]:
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

    network_factory = brax_network_factory(cfg, brax_networks)
    t0 = time.perf_counter()
    # The arguments, the adapter (brax_env) among them, are built inside the timed span: brax_total_s counts them.
    brax_ppo.train(**brax_train_kwargs(cfg, task, n_devices, epochs, num_timesteps, network_factory, progress))
    total_s = time.perf_counter() - t0
    return brax_rates(marks, epochs, num_timesteps, total_s)
