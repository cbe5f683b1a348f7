"""PPO (Schulman et al. 2017): the compiled training iteration.

One iteration is rollout -> values -> GAE -> ``update_epochs`` epochs of
``num_minibatches`` Adam steps -> observation statistics. :func:`make_train`
returns pure functions; ``Trainer.chunk`` scans ``iterations_per_chunk`` of
them and is the one function the host ``jax.jit``-s.

Several devices (``num_devices``, e.g. the host devices ppo_jax exposes on a
multi-core CPU): the chunk is a ``shard_map`` over a one-axis mesh. Each device
steps its slice of the env batch and updates on its slice of every minibatch;
gradients, advantage and observation statistics, the KL early stop and the
metrics are averaged across devices (``pmean``), so the parameters stay
identical everywhere and an update is that of the whole minibatch. The train
state keeps its global shapes, so checkpoints do not depend on the device count.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import envs
from ppo_jax import losses
from ppo_jax.config import TrainConfig
from ppo_jax.gae import compute_gae
from ppo_jax.networks import Networks, make_networks
from ppo_jax.normalize import RunningStats
from ppo_jax.normalize import update as update_stats
from ppo_jax.rollout import make_rollout, observe

Params = dict[str, Any]
Metrics = dict[str, jax.Array]


@struct.dataclass
class Hyperparams:
    """The traced numbers of a run: float32 scalars, so one program serves any value."""

    learning_rate: jax.Array
    gamma: jax.Array
    gae_lambda: jax.Array
    clip_eps: jax.Array
    vf_coef: jax.Array
    ent_coef: jax.Array
    max_grad_norm: jax.Array
    target_kl: jax.Array  # +inf when off
    reward_scale: jax.Array
    anneal_iterations: jax.Array  # learning rate reaches 0 here; +inf when not annealing

    @classmethod
    def from_config(cls, cfg: TrainConfig) -> Hyperparams:
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(
            learning_rate=f(cfg.learning_rate),
            gamma=f(cfg.gamma),
            gae_lambda=f(cfg.gae_lambda),
            clip_eps=f(cfg.clip_eps),
            vf_coef=f(cfg.vf_coef),
            ent_coef=f(cfg.ent_coef),
            max_grad_norm=f(cfg.max_grad_norm),
            target_kl=f(jnp.inf if cfg.target_kl is None else cfg.target_kl),
            reward_scale=f(cfg.reward_scale),
            anneal_iterations=f(cfg.num_iterations if cfg.anneal_lr else jnp.inf),
        )


@struct.dataclass
class TrainState:
    """Everything needed to continue a run bit for bit."""

    params: Params  # {"policy": ..., "value": ...}
    opt_state: optax.OptState
    obs_stats: RunningStats
    env_state: Any  # envs.wrappers.EpisodeStatsState, batched
    key: jax.Array  # uint32[2]
    iteration: jax.Array  # int32[]: iterations done; env steps = iteration * batch_size
    hparams: Hyperparams


@struct.dataclass
class Batch:
    """Flat ``[N, ...]`` training data of one iteration."""

    obs: jax.Array
    raw_action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    advantage: jax.Array
    ret: jax.Array


def _optimizer(max_grad_norm: jax.Array, adam_eps: float) -> optax.GradientTransformation:
    """Global-norm clipping then Adam's scaling; the step size is applied by the caller."""
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.scale_by_adam(eps=adam_eps))


def current_learning_rate(hp: Hyperparams, iteration: jax.Array) -> jax.Array:
    """Linear decay to zero at ``anneal_iterations`` (constant when that is infinite)."""
    frac = jnp.clip(1.0 - iteration.astype(jnp.float32) / hp.anneal_iterations, 0.0, 1.0)
    return hp.learning_rate * frac


@dataclasses.dataclass(frozen=True)
class Trainer:
    """The pure functions of one configured run (no state of their own)."""

    config: TrainConfig
    env: Any  # batched training env (all num_envs environments)
    networks: Networks
    init: Callable[[jax.Array], TrainState]
    iteration: Callable[[TrainState], tuple[TrainState, Metrics]]  # one device's view (see make_train)
    chunk: Callable[[TrainState], tuple[TrainState, Metrics]]
    metric_names: tuple[str, ...]
    devices: tuple[Any, ...]  # the chunk runs on these; the env batch is split over them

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
        """The jitted ``chunk`` traced for states laid out like ``state`` (donated): the
        first of :meth:`compile_chunk`'s stages (``.lower().compile()`` finishes it).

        The output state keeps :meth:`shardings`: XLA would otherwise give the
        zero-size leaves of MJX data (e.g. ``mocap_pos`` ``[B, 0, 3]``) back
        replicated, and the next call would be refused.
        """
        if len(self.devices) == 1:
            return jax.jit(self.chunk, donate_argnums=0).trace(state)
        shardings = self.shardings(state)
        replicated = NamedSharding(self.mesh, PartitionSpec())
        fn = jax.jit(self.chunk, donate_argnums=0, in_shardings=(shardings,), out_shardings=(shardings, replicated))
        return fn.trace(state)

    def place(self, state: TrainState) -> TrainState:
        """``state`` on :attr:`devices`, laid out as :meth:`shardings` says (call it on a
        fresh or restored state before the first ``chunk``)."""
        if len(self.devices) == 1:
            return jax.device_put(state, self.devices[0])
        return jax.jit(lambda s: s, out_shardings=self.shardings(state))(state)


#: Name of the mesh axis the env batch is split along.
AXIS = "envs"


def device_mesh(devices: tuple[Any, ...]) -> Mesh:
    """The one-axis mesh of ``devices`` along :data:`AXIS`."""
    return Mesh(np.array(devices), (AXIS,))


def state_specs(state: TrainState) -> TrainState:
    """``PartitionSpec`` of every leaf: the env axis of ``env_state`` on :data:`AXIS`."""
    split, whole = PartitionSpec(AXIS), PartitionSpec()
    specs = jax.tree.map(lambda _: whole, state)
    return specs.replace(env_state=jax.tree.map(lambda _: split, state.env_state))


def state_shardings(state: TrainState, mesh: Mesh) -> TrainState:
    """``NamedSharding`` of every leaf on ``mesh``, as :func:`state_specs` lays it out."""
    return jax.tree.map(lambda spec: NamedSharding(mesh, spec), state_specs(state))


def resolve_devices(cfg: TrainConfig) -> tuple[Any, ...]:
    """The devices of ``cfg.num_devices`` (``None``: as many local devices as give each
    a whole share of the envs and of each minibatch); refuses more than are visible.
    The native backend runs on one CPU device (refused elsewhere)."""
    available = jax.local_devices()
    if cfg.backend == "native":
        if available[0].platform != "cpu":
            raise ValueError(
                f"backend='native' runs MuJoCo's C engine on the host CPU, but JAX runs on "
                f"{available[0].platform}; use backend='mjx' there"
            )
        # One device; the mujoco.batch threads use the cores. A host callback inside a
        # shard_map over host devices deadlocks with one PJRT thread per device, and with
        # three it ran no faster than one device (docs/BENCHMARKS.md, native backend).
        return tuple(available[:1])
    n = len(available) if cfg.num_devices is None else cfg.num_devices
    if n > len(available):
        raise ValueError(
            f"num_devices={n} but only {len(available)} {available[0].platform} devices are visible; "
            f"use num_devices={len(available)} or fewer"
        )
    if cfg.num_devices is None:  # the largest count that divides the sizes
        while n > 1 and (cfg.num_envs % n or cfg.minibatch_size % n):
            n -= 1
    # An explicit count that does not divide the sizes is refused by TrainConfig's validation.
    return tuple(available[:n])


def make_train(cfg: TrainConfig, task: envs.Env | None = None) -> Trainer:
    """Builds the pure training functions for ``cfg`` on ``task`` (default: ``envs.make(cfg.env, backend=cfg.backend, **cfg.env_kwargs)``).

    ``Trainer.chunk`` runs on ``Trainer.devices``. ``Trainer.iteration`` is one
    device's iteration: with one device, the whole iteration on all ``num_envs``
    environments; with several, it runs only inside the chunk's ``shard_map``.
    """
    task = envs.make(cfg.env, backend=cfg.backend, **cfg.env_kwargs) if task is None else task
    devices = resolve_devices(cfg)
    n_dev = len(devices)
    axis = AXIS if n_dev > 1 else None
    env = envs.wrap_for_training(task, cfg.num_envs, cfg.episode_length)
    local_env = envs.wrap_for_training(task, cfg.num_envs // n_dev, cfg.episode_length) if axis else env
    networks = make_networks(cfg, task.action_size, task.action_low, task.action_high)
    rollout = make_rollout(local_env, networks, cfg.unroll_length, cfg.normalize_observations)
    see = lambda stats, obs: observe(cfg.normalize_observations, stats, obs)  # noqa: E731
    n_mb = cfg.num_minibatches
    local_batch, mb_size = cfg.batch_size // n_dev, cfg.minibatch_size // n_dev
    mean = (lambda x: jax.lax.pmean(x, axis)) if axis else (lambda x: x)  # noqa: E731
    total = (lambda x: jax.lax.psum(x, axis)) if axis else (lambda x: x)  # noqa: E731

    def init(key: jax.Array) -> TrainState:
        key, env_key, pi_key, v_key = jax.random.split(key, 4)
        env_state = env.reset(env_key)
        dummy = jnp.zeros((1, task.observation_size), jnp.float32)
        params = {"policy": networks.policy.init(pi_key, dummy), "value": networks.value.init(v_key, dummy)}
        return TrainState(
            params=params,
            # The threshold only enters `update`; the state's structure does not depend on it.
            opt_state=_optimizer(jnp.float32(1.0), cfg.adam_eps).init(params),
            obs_stats=RunningStats.create(task.observation_size),
            env_state=env_state,
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            hparams=Hyperparams.from_config(cfg),
        )

    def loss_fn(params: Params, mb: Batch, stats: RunningStats, hp: Hyperparams):
        obs = see(stats, mb.obs)
        mean, log_std = networks.policy.apply(params["policy"], obs)
        values = networks.value.apply(params["value"], obs)
        adv = losses.normalize_advantages(mb.advantage, axis_name=axis) if cfg.normalize_advantages else mb.advantage
        return losses.ppo_loss(
            log_prob=networks.box.log_prob(mean, log_std, mb.raw_action),
            old_log_prob=mb.log_prob,
            advantages=adv,
            values=values,
            old_values=mb.value,
            returns=mb.ret,
            entropy=networks.box.entropy(log_std),
            clip_eps=hp.clip_eps,
            vf_coef=hp.vf_coef,
            ent_coef=hp.ent_coef,
            clip_value=cfg.clip_value,
        )

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def sgd_step(params: Params, opt_state: Any, mb: Batch, stats: RunningStats, hp: Hyperparams, lr: jax.Array):
        (_, metrics), grads = grad_fn(params, mb, stats, hp)
        grads, metrics = mean(grads), mean(metrics)  # the whole minibatch's, on every device
        updates, opt_state = _optimizer(hp.max_grad_norm, cfg.adam_eps).update(grads, opt_state, params)
        params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
        return params, opt_state, {**metrics, "grad_norm": optax.global_norm(grads)}

    def update(state: TrainState, batch: Batch, lr: jax.Array, key: jax.Array):
        hp, stats = state.hparams, state.obs_stats

        def minibatch(carry, mb: Batch):
            params, opt_state, stopped = carry

            def apply(args):
                params, opt_state = args
                params, opt_state, m = sgd_step(params, opt_state, mb, stats, hp, lr)
                return params, opt_state, m, jnp.float32(1.0)

            def skip(args):
                params, opt_state = args
                shapes = jax.eval_shape(sgd_step, params, opt_state, mb, stats, hp, lr)[2]
                zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
                return params, opt_state, zeros, jnp.float32(0.0)

            params, opt_state, m, applied = jax.lax.cond(stopped, skip, apply, (params, opt_state))
            return (params, opt_state, stopped), (m, applied)

        def epoch(carry, epoch_key):
            params, opt_state, stopped = carry
            perm = jax.random.permutation(epoch_key, local_batch)
            mbs = jax.tree.map(lambda x: x[perm].reshape((n_mb, mb_size) + x.shape[1:]), batch)
            (params, opt_state, _), (m, applied) = jax.lax.scan(minibatch, (params, opt_state, stopped), mbs)
            n = jnp.maximum(applied.sum(), 1.0)
            epoch_metrics = jax.tree.map(lambda x: jnp.sum(x * applied) / n, m)
            stopped = stopped | (epoch_metrics["approx_kl"] > hp.target_kl)
            return (params, opt_state, stopped), (epoch_metrics, applied.sum())

        keys = jax.random.split(key, cfg.update_epochs)
        (params, opt_state, _), (m, applied) = jax.lax.scan(
            epoch, (state.params, state.opt_state, jnp.zeros((), bool)), keys
        )
        weights = applied / jnp.maximum(applied.sum(), 1.0)
        metrics = jax.tree.map(lambda x: jnp.sum(x * weights), m)
        metrics["minibatch_updates"] = applied.sum()
        return params, opt_state, metrics

    def iteration(state: TrainState) -> tuple[TrainState, Metrics]:
        hp = state.hparams
        key, rollout_key, update_key = jax.random.split(state.key, 3)
        if axis:  # each device its own actions and minibatches
            device = jax.lax.axis_index(axis)
            rollout_key, update_key = jax.random.fold_in(rollout_key, device), jax.random.fold_in(update_key, device)
        env_state, tr, sums = rollout(state.params["policy"], state.obs_stats, state.env_state, rollout_key)

        values = networks.value.apply(state.params["value"], see(state.obs_stats, tr.obs))
        next_values = networks.value.apply(state.params["value"], see(state.obs_stats, tr.final_obs))
        advantages, returns = compute_gae(
            tr.reward * hp.reward_scale, values, next_values, tr.terminated, tr.truncated, hp.gamma, hp.gae_lambda
        )
        flat = lambda x: x.reshape((local_batch,) + x.shape[2:])  # noqa: E731
        batch = Batch(
            flat(tr.obs), flat(tr.raw_action), flat(tr.log_prob), flat(values), flat(advantages), flat(returns)
        )

        lr = current_learning_rate(hp, state.iteration)
        params, opt_state, train_metrics = update(state, batch, lr, update_key)
        obs_stats = update_stats(state.obs_stats, tr.obs, axis) if cfg.normalize_observations else state.obs_stats

        steps = jnp.float32(cfg.batch_size)
        metrics = {f"train/{k}": v for k, v in train_metrics.items()}
        metrics["train/learning_rate"] = lr
        metrics["train/param_norm"] = optax.global_norm(params)
        metrics["train/value_mean"] = mean(values.mean())
        metrics["train/return_target_mean"] = mean(returns.mean())
        sums = total(sums)
        metrics["episode/count"] = sums.count
        metrics["episode/return"] = sums.return_sum / jnp.maximum(sums.count, 1.0)
        metrics["episode/length"] = sums.length_sum / jnp.maximum(sums.count, 1.0)
        metrics["rollout/reward"] = mean(tr.reward.mean())
        metrics["rollout/terminated"] = mean(tr.terminated.mean())
        metrics["rollout/truncated"] = mean(tr.truncated.mean())
        metrics.update({f"env/{k}": v / steps for k, v in sums.metric_sums.items()})
        new_state = TrainState(params, opt_state, obs_stats, env_state, key, state.iteration + 1, hp)
        return new_state, metrics

    def local_chunk(state: TrainState) -> tuple[TrainState, Metrics]:
        """``iterations_per_chunk`` iterations; metrics stacked along a leading axis."""
        return jax.lax.scan(lambda s, _: iteration(s), state, None, length=cfg.iterations_per_chunk)

    state_shape = jax.eval_shape(init, jax.random.PRNGKey(0))
    if axis:
        specs, mesh = state_specs(state_shape), device_mesh(devices)
        # check_vma=False: MJX's solver has lax.cond branches whose outputs differ in
        # their varying-axis types; every output here is made device-invariant by pmean.
        chunk = jax.shard_map(
            local_chunk,
            mesh=mesh,
            in_specs=(specs,),
            out_specs=(specs, PartitionSpec()),
            check_vma=False,
        )
        # Shapes laid out as the compiled chunk's inputs are (Trainer.shardings), so that
        # this trace is the one jit reuses when the chunk is compiled, not a second one.
        state_shape = jax.tree.map(
            lambda x, sharding: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding),
            state_shape,
            state_shardings(state_shape, mesh),
        )
    else:
        chunk = local_chunk
    names = tuple(sorted(jax.eval_shape(chunk, state_shape)[1]))
    return Trainer(cfg, env, networks, init, iteration, chunk, names, devices)
