"""What the trainer and an algorithm agree on.

An algorithm module (``ppo``, ``a2c``, ``trpo``) provides (:class:`Algorithm`):

- ``ConfigFields``: a frozen dataclass of the :class:`~ppo_jax.config.TrainConfig`
  fields only it reads, each declared with its kind (:func:`ppo_jax.algos.fields.setting`)
  and its ``--help`` docstring; TrainConfig has them as its own (a base class of it);
- ``DEFAULTS``: its defaults of the config fields it reads whose default is its own
  (the config fills them in; a field of another algorithm's stays unset);
- ``check(cfg)``: raises ``ValueError`` for values of its settings it cannot run with;
- ``TracedParams``: a subclass of :class:`TracedParams` with the traced settings it
  reads (the config checks on import that these are its traced fields);
- ``make_learner(ctx) -> Learner``: its optimiser state and its update rule.

The trainer (:mod:`ppo_jax.core.trainer`) does everything else: rollout, values,
GAE, observation statistics, metrics, the chunk and the device mesh.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from ppo_jax.core.networks import Networks
from ppo_jax.core.normalize import RunningStats

Params = dict[str, Any]  # {"policy": ..., "value": ...}


Metrics = dict[str, jax.Array]


@struct.dataclass
class TracedParams:
    """The traced settings every algorithm reads, as float32 scalars in the train state, so
    one compiled program serves any value. Subclasses add their own fields; :meth:`from_config`
    fills each field from the config field of the same name (``anneal_iterations`` from
    ``anneal_lr``, :data:`FROM_SETTING`)."""

    learning_rate: jax.Array
    gamma: jax.Array
    gae_lambda: jax.Array
    reward_scale: jax.Array
    reward_clip: jax.Array  # normalised rewards are clipped to +-this (``normalize_rewards``)
    anneal_iterations: jax.Array  # learning rate reaches 0 here; +inf when not annealing

    @classmethod
    def setting_names(cls) -> tuple[str, ...]:
        """The config fields these numbers come from."""
        return tuple(FROM_SETTING.get(f.name, f.name) for f in dataclasses.fields(cls))

    @classmethod
    def from_config(cls, cfg: Any) -> TracedParams:
        def value(name: str) -> Any:
            if name == "anneal_iterations":
                return cfg.num_iterations if cfg.anneal_lr else jnp.inf
            v = getattr(cfg, name)
            return jnp.inf if v is None else v  # an unset bound (ppo's target_kl) never binds

        return cls(**{f.name: jnp.asarray(value(f.name), jnp.float32) for f in dataclasses.fields(cls)})


#: The traced numbers not named as the config field they come from.
FROM_SETTING = {"anneal_iterations": "anneal_lr"}


def current_learning_rate(hp: TracedParams, iteration: jax.Array) -> jax.Array:
    """Linear decay to zero at ``anneal_iterations`` (constant when that is infinite)."""
    frac = jnp.clip(1.0 - iteration.astype(jnp.float32) / hp.anneal_iterations, 0.0, 1.0)
    return hp.learning_rate * frac


@struct.dataclass
class Samples:
    """One iteration's training data, flat ``[N, ...]`` (one device's share of it)."""

    obs: jax.Array  # raw observations (the update normalises them)
    raw_action: jax.Array  # the Gaussian sample, before clipping or squashing
    log_prob: jax.Array  # behaviour log-probability of raw_action
    value: jax.Array  # V(obs) at rollout time
    advantage: jax.Array  # GAE(lambda), not normalised
    ret: jax.Array  # advantage + value: the value target


def pmean_packed(tree: Any, axis: str) -> Any:
    """``jax.lax.pmean(tree, axis)``, the leaves of each dtype packed into one vector."""
    leaves, treedef = jax.tree.flatten(tree)
    out: list[Any] = list(leaves)
    for dtype in sorted({x.dtype for x in leaves}, key=str):
        idx = [i for i, x in enumerate(leaves) if x.dtype == dtype]
        flat = jax.lax.pmean(jnp.concatenate([jnp.ravel(leaves[i]) for i in idx]), axis)
        offset = 0
        for i in idx:
            size = leaves[i].size
            out[i] = flat[offset : offset + size].reshape(leaves[i].shape)
            offset += size
    return jax.tree.unflatten(treedef, out)


@dataclasses.dataclass(frozen=True)
class Context:
    """What an update rule may use: the config, the networks, and the device axis.

    Inside the chunk's ``shard_map`` each device holds ``1 / num_devices`` of the
    samples; :meth:`mean_over_devices` averages over them (the identity on one device).
    """

    cfg: Any  # the run's TrainConfig: the config imports the algorithms, so they name what they read
    networks: Networks
    axis: str | None  # mesh axis name inside shard_map; None on one device
    num_devices: int

    def mean_over_devices(self, tree: Any) -> Any:
        """The mean over devices of every leaf (each device's value is a mean over
        equal-sized shares, so this is the mean over the whole batch).

        The leaves travel as one flat vector per dtype: one collective, not one per
        leaf, which is what a cross-process collective costs (docs/DISTRIBUTED.md).
        """
        return pmean_packed(tree, self.axis) if self.axis else tree

    def policy(self, policy_params: Any, stats: RunningStats, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(mean, log_std)`` of the Gaussian over raw actions."""
        return self.networks.gaussian(policy_params, stats, obs)

    def value(self, value_params: Any, stats: RunningStats, obs: jax.Array) -> jax.Array:
        return self.networks.value_of(value_params, stats, obs)

    @property
    def local_batch(self) -> int:
        """Samples on each device."""
        return self.cfg.batch_size // self.num_devices

    @property
    def local_minibatch(self) -> int:
        """Samples of one minibatch on each device."""
        return self.cfg.minibatch_size // self.num_devices


def shuffled_minibatches(ctx: Context, samples: Samples, key: jax.Array) -> Samples:
    """This device's ``samples`` in a random order, as ``[num_minibatches, minibatch, ...]``."""
    perm = jax.random.permutation(key, ctx.local_batch)
    shape = (ctx.cfg.num_minibatches, ctx.local_minibatch)
    return jax.tree.map(lambda x: x[perm].reshape(shape + x.shape[1:]), samples)


#: ``update(params, opt_state, samples, obs_stats, hparams, learning_rate, key)
#: -> (params, opt_state, metrics)``; metrics are scalars, equal on every device.
Update = Callable[[Params, Any, Samples, RunningStats, Any, jax.Array, jax.Array], tuple[Params, Any, Metrics]]


@dataclasses.dataclass(frozen=True)
class Learner:
    """An algorithm's part of the compiled iteration."""

    init: Callable[[Params], Any]  # optimiser state of fresh parameters
    update: Update


class Algorithm(Protocol):
    """What an algorithm module provides (``ppo_jax.algos.ppo`` is one)."""

    ConfigFields: type  # the config fields only it reads (a frozen dataclass, a base of TrainConfig)
    DEFAULTS: dict[str, Any]  # its defaults of the config fields whose default is its own
    TracedParams: type[TracedParams]  # its traced numbers

    DIVERGENCE_ADVICE: str  # what to try when a run's losses or parameters become non-finite

    def check(self, cfg: Any) -> None:
        """Raises ``ValueError`` naming the field, the value and one that would work, for a
        value of its settings it cannot run with (the config checks the fields it declares)."""
        ...

    def make_learner(self, ctx: Context) -> Learner: ...

    def program_config(self, base: Any, configs: Any) -> Any:
        """The config the one compiled program of ``configs`` (runs sharing ``base``'s sizes)
        is built from: ``base``, or ``base`` with the settings that shape the program as the
        runs need them."""
        ...
