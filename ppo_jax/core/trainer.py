"""The algorithm-agnostic trainer: train state, device mesh and one run's compiled chunk.

One iteration is rollout -> values -> GAE -> the algorithm's update (:mod:`ppo_jax.algos`)
-> observation statistics -> metrics; ``Trainer.chunk`` scans ``iterations_per_chunk`` of
them. On several devices the chunk is a ``shard_map`` over a one-axis mesh: each device
steps its slice of the env batch, the algorithm averages gradients and statistics across
devices, and the train state keeps its global shapes. :mod:`ppo_jax.core.program` builds
the program of one run or of K runs from it; docs/ARCHITECTURE.md has why.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import envs
from ppo_jax import algos
from ppo_jax.algos.base import Context, Learner, Metrics, Params, Samples, TracedParams, current_learning_rate
from ppo_jax.config import TrainConfig, check_device_split, devices_per_process
from ppo_jax.core.gae import compute_gae
from ppo_jax.core.networks import Networks, make_networks
from ppo_jax.core.normalize import RunningStats, scale_rewards
from ppo_jax.core.normalize import update as update_stats
from ppo_jax.core.rollout import make_rollout


@struct.dataclass
class TrainState:
    """Everything needed to continue a run bit for bit."""

    params: Params  # {"policy": ..., "value": ...}
    opt_state: optax.OptState  # the algorithm's optimiser state
    obs_stats: RunningStats
    env_state: Any  # envs.wrappers.EpisodeStatsState, batched
    return_stats: RunningStats  # [1]: of the discounted return (``normalize_rewards``)
    discounted_return: jax.Array  # [num_envs]: each env's discounted return so far this episode
    key: jax.Array  # uint32[2]
    iteration: jax.Array  # int32[]: iterations done; env steps = iteration * batch_size
    hparams: TracedParams  # the algorithm's traced numbers

    @property
    def policy_params(self) -> Any:
        """The policy network's parameters (what acting needs, with :attr:`obs_stats`)."""
        return self.params["policy"]


@dataclasses.dataclass(frozen=True)
class Trainer:
    """The pure functions of one configured run (no state of their own)."""

    config: TrainConfig
    env: Any  # batched training env (all num_envs environments)
    networks: Networks
    init: Callable[[jax.Array], TrainState]
    iteration: Callable[[TrainState], tuple[TrainState, Metrics]]  # one device's view (see make_train)
    chunk: Callable[[TrainState], tuple[TrainState, Metrics]]
    devices: tuple[Any, ...]  # the chunk runs on these; the env batch is split over them
    state_shape: Any  # the train state's ShapeDtypeStructs, laid out as the chunk takes them

    @functools.cached_property
    def metric_names(self) -> tuple[str, ...]:
        """The names of the chunk's metrics (traces the chunk; a compiled chunk's
        ``out_info`` has them without a trace)."""
        return tuple(sorted(jax.eval_shape(self.chunk, self.state_shape)[1]))

    @property
    def mesh(self) -> Mesh:
        """The one-axis (:data:`AXIS`) mesh of :attr:`devices` the chunk's ``shard_map`` uses."""
        return device_mesh(self.devices)

    def shardings(self, state: TrainState) -> Any:
        """The placement of every leaf of ``state`` the chunk works on: the env
        states split along the env axis over :attr:`devices`, the rest replicated."""
        return state_shardings(state, self.mesh)

    def compile_chunk(self, state: TrainState) -> Callable[[TrainState], tuple[TrainState, Metrics]]:
        """``chunk`` compiled ahead of time for states laid out like ``state`` (donated)."""
        return self.trace_chunk(state).lower().compile()

    def trace_chunk(self, state: TrainState) -> jax.stages.Traced:
        """:meth:`jit_chunk` traced for ``state``: the first of :meth:`compile_chunk`'s stages."""
        return self.jit_chunk().trace(state)

    def jit_chunk(self) -> Any:
        """``chunk`` under ``jax.jit``, its input state donated. On several devices its output
        state keeps :meth:`shardings` (XLA would give the zero-size leaves of MJX data, e.g.
        ``mocap_pos`` ``[B, 0, 3]``, back replicated, and the next call would refuse them)."""
        if len(self.devices) == 1:
            return jax.jit(self.chunk, donate_argnums=0)
        shardings = self.shardings(self.state_shape)
        replicated = NamedSharding(self.mesh, PartitionSpec())
        return jax.jit(self.chunk, donate_argnums=0, in_shardings=(shardings,), out_shardings=(shardings, replicated))

    def place(self, state: TrainState) -> TrainState:
        """``state`` on :attr:`devices`, laid out as :meth:`shardings` says (call it on a
        fresh or restored state before the first ``chunk``)."""
        if len(self.devices) == 1:
            return jax.device_put(state, self.devices[0])
        return jax.jit(lambda s: s, out_shardings=self.shardings(state))(state)


#: Name of the mesh axis the env batch is split along.
AXIS = "envs"


def run_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """``(init_key, eval_key)`` of the run with ``seed``: the one place a seed becomes keys.
    ``init_key`` starts :attr:`Trainer.init` (parameters, env resets, the training stream),
    ``eval_key`` the evaluations. Every tool that says "seed S" (the loop, sweeps, scripts,
    the notebook) derives its keys here, so its seed S is the run ``--seed S`` trains."""
    init_key, eval_key = jax.random.split(jax.random.PRNGKey(seed))
    return init_key, eval_key


def device_mesh(devices: tuple[Any, ...]) -> Mesh:
    """The one-axis mesh of ``devices`` along :data:`AXIS`."""
    return Mesh(np.array(devices), (AXIS,))


def state_specs(state: TrainState) -> TrainState:
    """``PartitionSpec`` of every leaf: the env axis of ``env_state`` and
    ``discounted_return`` on :data:`AXIS`."""
    split, whole = PartitionSpec(AXIS), PartitionSpec()
    specs = jax.tree.map(lambda _: whole, state)
    return specs.replace(env_state=jax.tree.map(lambda _: split, state.env_state), discounted_return=split)


def state_shardings(state: TrainState, mesh: Mesh) -> TrainState:
    """``NamedSharding`` of every leaf on ``mesh``, as :func:`state_specs` lays it out."""
    return jax.tree.map(lambda spec: NamedSharding(mesh, spec), state_specs(state))


def resolve_devices(cfg: TrainConfig, runs: int = 1) -> tuple[Any, ...]:
    """The devices of the program of ``runs`` runs of ``cfg``: the one place the device rules live.

    - The native backend: one CPU device per process (its ``mujoco.batch`` threads use the
      cores); refused on another platform.
    - One run: it splits its env batch over ``cfg.num_devices`` local devices of each process
      (``None``: as many as give each device a whole share of the envs and of each minibatch);
      more than are visible is refused. With several processes every process returns the same
      tuple, its own devices among the others'.
    - K > 1 runs (one process): as many local devices as divide K, at most ``cfg.num_devices``.
    """
    available = jax.local_devices()
    processes = jax.process_count()
    fixed = devices_per_process(cfg)
    if cfg.backend == "native" and available[0].platform != "cpu":
        raise ValueError(
            f"backend='native' runs MuJoCo's C engine on the host CPU, but JAX runs on "
            f"{available[0].platform}; use backend='mjx' there"
        )
    if runs > 1:
        n = min(len(available), fixed or len(available))
        while runs % n:
            n -= 1
    else:
        n = len(available) if fixed is None else fixed
        if n > len(available):
            raise ValueError(
                f"num_devices={n} but only {len(available)} {available[0].platform} devices are visible"
                f"{' to each process' if processes > 1 else ''}; use num_devices={len(available)} or fewer"
            )
        if fixed is None:  # the largest count that divides the sizes
            while n > 1 and (cfg.num_envs % (n * processes) or cfg.minibatch_size % (n * processes)):
                n -= 1
    # An explicit count that does not divide the sizes is refused by TrainConfig's validation.
    if processes == 1:
        return tuple(available[:n])
    check_device_split(cfg, processes, n)  # the count may come from a cluster launcher
    each = [[d for d in jax.devices() if d.process_index == p][:n] for p in range(processes)]
    return tuple(d for devices in each for d in devices)


def resolve_backend(cfg: TrainConfig, log: Callable[[str], None] = lambda _: None) -> TrainConfig:
    """``cfg`` with ``backend="auto"`` resolved (:func:`envs.resolve_backend`) for a MuJoCo
    task, the choice ``log``-ged with its reason; other configs as they are (a pure-JAX task
    such as pointmass keeps ``auto``: it runs the same on both)."""
    if cfg.backend != "auto" or not envs.is_mujoco(cfg.env):  # a pure-JAX task runs the same on both
        return cfg
    backend, why = envs.resolve_backend(cfg.backend)
    try:
        resolved = cfg.replace(backend=backend)  # validated: what the chosen backend refuses
    except ValueError as err:
        other = "mjx" if backend == "native" else "native"
        raise ValueError(f"--backend auto chose {backend} ({why}): {err}; or pass --backend {other}") from None
    log(f"physics: {backend} ({why}; --backend mjx or native chooses)")
    return resolved


def make_train(
    cfg: TrainConfig,
    task: envs.Env | None = None,
    max_vmap: int | None = None,
    devices: tuple[Any, ...] | None = None,
) -> Trainer:
    """Builds the pure training functions for ``cfg`` on ``task`` (default:
    ``envs.make(cfg.env, backend=cfg.backend, **cfg.env_kwargs)``; ``backend="auto"`` is
    resolved first, and ``Trainer.config`` holds the resolved one). Traces only
    ``init``, for the train state's shapes; the chunk is traced when it is compiled.
    ``max_vmap`` caps the environments stepped in one ``jax.vmap`` (default: the
    task's ``max_vmap``); ``devices``: where the chunk runs (default: :func:`resolve_devices`).

    ``Trainer.iteration`` is one device's iteration: with one device, the whole iteration on
    all ``num_envs`` environments; with several, it runs only inside the chunk's ``shard_map``.
    """
    algo = algos.get(cfg.algo)
    cfg = resolve_backend(cfg)
    task = envs.make(cfg.env, backend=cfg.backend, **cfg.env_kwargs) if task is None else task
    devices = resolve_devices(cfg) if devices is None else devices
    n_dev = len(devices)
    axis = AXIS if n_dev > 1 else None
    env = envs.wrap_for_training(task, cfg.num_envs, cfg.episode_length, max_vmap)
    local_env = envs.wrap_for_training(task, cfg.num_envs // n_dev, cfg.episode_length, max_vmap) if axis else env
    networks = make_networks(cfg, task.action_size, task.action_low, task.action_high)
    ctx = Context(cfg, networks, axis, n_dev)
    learner = algo.make_learner(ctx)

    def init(key: jax.Array) -> TrainState:
        key, env_key, pi_key, v_key = jax.random.split(key, 4)
        env_state = env.reset(env_key)
        dummy = jnp.zeros((1, task.observation_size), jnp.float32)
        params = {"policy": networks.policy.init(pi_key, dummy), "value": networks.value.init(v_key, dummy)}
        return TrainState(
            params=params,
            opt_state=learner.init(params),
            obs_stats=RunningStats.create(task.observation_size),
            env_state=env_state,
            return_stats=RunningStats.create(1),
            discounted_return=jnp.zeros(cfg.num_envs, jnp.float32),
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            hparams=algo.TracedParams.from_config(cfg),
        )

    iteration = make_iteration(ctx, learner, make_rollout(local_env, networks, cfg.unroll_length))

    def local_chunk(state: TrainState) -> tuple[TrainState, Metrics]:
        """``iterations_per_chunk`` iterations; metrics stacked along a leading axis."""
        return jax.lax.scan(lambda s, _: iteration(s), state, None, length=cfg.iterations_per_chunk)

    state_shape = jax.eval_shape(init, jax.random.PRNGKey(0))
    chunk, state_shape = _over_devices(local_chunk, state_shape, devices)
    return Trainer(cfg, env, networks, init, iteration, chunk, devices, state_shape)


def make_iteration(
    ctx: Context, learner: Learner, rollout: Callable[..., Any]
) -> Callable[[TrainState], tuple[TrainState, Metrics]]:
    """One device's iteration: rollout, values, (scaled) rewards, GAE, the update, statistics."""
    cfg, axis = ctx.cfg, ctx.axis

    def iteration(state: TrainState) -> tuple[TrainState, Metrics]:
        hp = state.hparams
        key, rollout_key, update_key = jax.random.split(state.key, 3)
        if axis:  # each device its own actions and minibatches
            device = jax.lax.axis_index(axis)
            rollout_key, update_key = jax.random.fold_in(rollout_key, device), jax.random.fold_in(update_key, device)
        env_state, tr, sums = rollout(state.params["policy"], state.obs_stats, state.env_state, rollout_key)

        values = ctx.value(state.params["value"], state.obs_stats, tr.obs)
        next_values = ctx.value(state.params["value"], state.obs_stats, tr.final_obs)
        reward, return_stats, discounted_return = tr.reward, state.return_stats, state.discounted_return
        if cfg.normalize_rewards:
            reward, return_stats, discounted_return = scale_rewards(
                tr.reward, tr.terminated | tr.truncated, return_stats, discounted_return, hp.gamma, hp.reward_clip, axis
            )
        advantages, returns = compute_gae(
            reward * hp.reward_scale, values, next_values, tr.terminated, tr.truncated, hp.gamma, hp.gae_lambda
        )
        flat = lambda x: x.reshape((ctx.local_batch,) + x.shape[2:])  # noqa: E731
        samples = Samples(
            flat(tr.obs), flat(tr.raw_action), flat(tr.log_prob), flat(values), flat(advantages), flat(returns)
        )

        lr = current_learning_rate(hp, state.iteration)
        params, opt_state, train_metrics = learner.update(
            state.params, state.opt_state, samples, state.obs_stats, hp, lr, update_key
        )
        obs_stats = update_stats(state.obs_stats, tr.obs, axis) if cfg.normalize_observations else state.obs_stats
        metrics = _metrics(ctx, train_metrics, lr, params, values, returns, tr, sums)
        new_state = TrainState(
            params, opt_state, obs_stats, env_state, return_stats, discounted_return, key, state.iteration + 1, hp
        )
        return new_state, metrics

    return iteration


def _metrics(ctx: Context, train: Metrics, lr: jax.Array, params: Params, values, returns, tr, sums) -> Metrics:
    """The iteration's metrics: the update's (``train/``), the rollout's and its episodes'."""
    mean = ctx.mean_over_devices
    sums = jax.lax.psum(sums, ctx.axis) if ctx.axis else sums  # the episodes of every device
    metrics = {f"train/{k}": v for k, v in train.items()}
    metrics["train/learning_rate"] = lr
    metrics["train/param_norm"] = optax.global_norm(params)
    metrics["train/value_mean"] = mean(values.mean())
    metrics["train/return_target_mean"] = mean(returns.mean())
    metrics["episode/count"] = sums.count
    metrics["episode/return"] = sums.return_sum / jnp.maximum(sums.count, 1.0)
    metrics["episode/length"] = sums.length_sum / jnp.maximum(sums.count, 1.0)
    metrics["rollout/reward"] = mean(tr.reward.mean())
    metrics["rollout/terminated"] = mean(tr.terminated.mean())
    metrics["rollout/truncated"] = mean(tr.truncated.mean())
    steps = jnp.float32(ctx.cfg.batch_size)
    metrics.update({f"env/{k}": v / steps for k, v in sums.metric_sums.items()})
    return metrics


def _over_devices(local_chunk: Callable[..., Any], state_shape: Any, devices: tuple[Any, ...]) -> tuple[Any, Any]:
    """``(chunk, state_shape)``: ``local_chunk`` as a ``shard_map`` over ``devices`` (as it is
    on one), and the state's shapes laid out as the chunk takes them (:meth:`Trainer.shardings`),
    so that a trace of them is the one jit reuses when the chunk is compiled."""
    if len(devices) == 1:
        return local_chunk, state_shape
    specs, mesh = state_specs(state_shape), device_mesh(devices)
    # check_vma=False: MJX's solver has lax.cond branches whose outputs differ in
    # their varying-axis types; every output here is made device-invariant by pmean.
    chunk = jax.shard_map(
        local_chunk, mesh=mesh, in_specs=(specs,), out_specs=(specs, PartitionSpec()), check_vma=False
    )
    laid_out = jax.tree.map(
        lambda x, sharding: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding),
        state_shape,
        state_shardings(state_shape, mesh),
    )
    return chunk, laid_out
