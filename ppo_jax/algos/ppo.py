"""PPO (Schulman et al. 2017): ``update_epochs`` epochs of ``num_minibatches``
Adam steps on the clipped surrogate ``L_CLIP - c1 L_VF + c2 H``, stopping the
remaining epochs once an epoch's mean approximate KL exceeds ``target_kl``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from ppo_jax.algos import base
from ppo_jax.algos.base import Context, Learner, Metrics, Params, Samples
from ppo_jax.algos.fields import check_positive, setting
from ppo_jax.core import losses
from ppo_jax.core.normalize import RunningStats


@dataclasses.dataclass(frozen=True)
class ConfigFields:
    """The config fields only PPO reads (``None`` until the config takes :data:`DEFAULTS`)."""

    clip_eps: float | None = setting(None, kind="traced")
    """ppo: ratio clip range (and value clip range when ``clip_value``), 0.2."""
    clip_value: bool | None = setting(None, kind="static")
    """ppo: clip the value update around the rollout's value predictions (off)."""


#: The config fields PPO reads whose default is its own, at those defaults.
DEFAULTS: dict[str, Any] = dict(
    unroll_length=32,
    num_minibatches=8,
    update_epochs=4,
    learning_rate=3e-4,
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


def check(cfg: Any) -> None:
    """PPO's own settings (a ``target_kl`` of ``None`` never stops the epochs)."""
    check_positive(cfg, "clip_eps", DEFAULTS["clip_eps"])


@struct.dataclass
class TracedParams(base.TracedParams):
    clip_eps: jax.Array
    vf_coef: jax.Array
    ent_coef: jax.Array
    max_grad_norm: jax.Array
    target_kl: jax.Array  # +inf when off


def optimizer(max_grad_norm: jax.Array, adam_eps: float) -> optax.GradientTransformation:
    """Global-norm clipping then Adam's scaling; the step size is applied by the caller."""
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.scale_by_adam(eps=adam_eps))


def loss(ctx: Context, params: Params, mb: Samples, stats: RunningStats, hp: TracedParams):
    """``-(L_CLIP - c1 L_VF + c2 H)`` on one minibatch (advantages already normalised
    where the config says so, see :func:`epoch`) and its metrics."""
    cfg = ctx.cfg
    mean, log_std = ctx.policy(params["policy"], stats, mb.obs)
    values = ctx.value(params["value"], stats, mb.obs)
    return losses.ppo_loss(
        log_prob=ctx.networks.box.log_prob(mean, log_std, mb.raw_action),
        old_log_prob=mb.log_prob,
        advantages=mb.advantage,
        values=values,
        old_values=mb.value,
        returns=mb.ret,
        entropy=ctx.networks.box.entropy(log_std),
        clip_eps=hp.clip_eps,
        vf_coef=hp.vf_coef,
        ent_coef=hp.ent_coef,
        clip_value=cfg.clip_value,
    )


def sgd_step(ctx: Context, params: Params, opt_state: Any, mb: Samples, stats: RunningStats, hp: TracedParams, lr):
    """One Adam step on the whole minibatch (every device's share of it)."""
    (_, metrics), grads = jax.value_and_grad(functools.partial(loss, ctx), has_aux=True)(params, mb, stats, hp)
    grads, metrics = ctx.mean_over_devices((grads, metrics))  # one collective for both
    updates, opt_state = optimizer(hp.max_grad_norm, ctx.cfg.adam_eps).update(grads, opt_state, params)
    params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state, {**metrics, "grad_norm": optax.global_norm(grads)}


def minibatch_step(ctx: Context, stats, hp, lr, carry, mb: Samples):
    """``sgd_step``, or nothing once the epochs have stopped (metrics then count as 0).

    Without a KL bound (``target_kl=None``) the epochs never stop, and the step is taken
    as it is: a ``lax.cond`` would copy the parameters and both Adam moments into its
    result on every step (about a tenth of a 64-sample step of 256x256 networks).
    """
    params, opt_state, stopped = carry
    step = functools.partial(sgd_step, ctx)
    if ctx.cfg.target_kl is None:
        params, opt_state, m = step(params, opt_state, mb, stats, hp, lr)
        return (params, opt_state, stopped), (m, jnp.float32(1.0))

    def apply(args):
        params, opt_state, m = step(*args, mb, stats, hp, lr)
        return params, opt_state, m, jnp.float32(1.0)

    def skip(args):
        shapes = jax.eval_shape(step, *args, mb, stats, hp, lr)[2]
        return *args, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes), jnp.float32(0.0)

    params, opt_state, m, applied = jax.lax.cond(stopped, skip, apply, (params, opt_state))
    return (params, opt_state, stopped), (m, applied)


def epoch(ctx: Context, samples: Samples, stats, hp: TracedParams, lr, carry, key):
    """One pass over ``samples`` in shuffled minibatches; stops the next epochs past ``target_kl``.

    Each minibatch's advantages are normalised over that minibatch (every device's share
    of it), all minibatches at once: two collectives per epoch, not two per minibatch.
    """
    mbs = base.shuffled_minibatches(ctx, samples, key)
    if ctx.cfg.normalize_advantages:
        mbs = mbs.replace(advantage=losses.normalize_advantages(mbs.advantage, axis_name=ctx.axis))
    params, opt_state, stopped = carry
    step = functools.partial(minibatch_step, ctx, stats, hp, lr)
    (params, opt_state, _), (m, applied) = jax.lax.scan(step, (params, opt_state, stopped), mbs)
    n = jnp.maximum(applied.sum(), 1.0)
    epoch_metrics = jax.tree.map(lambda x: jnp.sum(x * applied) / n, m)
    stopped = stopped | (epoch_metrics["approx_kl"] > hp.target_kl)
    return (params, opt_state, stopped), (epoch_metrics, applied.sum())


def make_learner(ctx: Context) -> Learner:
    def update(params: Params, opt_state, samples: Samples, stats, hp: TracedParams, lr, key):
        keys = jax.random.split(key, ctx.cfg.update_epochs)
        one_epoch = functools.partial(epoch, ctx, samples, stats, hp, lr)
        (params, opt_state, _), (m, applied) = jax.lax.scan(one_epoch, (params, opt_state, jnp.zeros((), bool)), keys)
        weights = applied / jnp.maximum(applied.sum(), 1.0)
        metrics: Metrics = jax.tree.map(lambda x: jnp.sum(x * weights), m)
        metrics["minibatch_updates"] = applied.sum()
        return params, opt_state, metrics

    # The clipping threshold only enters `update`; the state's structure does not depend on it.
    return Learner(init=lambda params: optimizer(jnp.float32(1.0), ctx.cfg.adam_eps).init(params), update=update)


#: What to try when a PPO run's losses or parameters become non-finite.
DIVERGENCE_ADVICE = "a lower --learning-rate, a lower --max-grad-norm, or --reward-scale below 1"


def program_config(base: Any, configs: Sequence[Any]) -> Any:
    """The config the one compiled program of ``configs`` (runs sharing ``base``'s sizes) is built
    from. Whether the epochs can stop early shapes the program (:func:`minibatch_step`); the bound
    itself is traced, so one program serves every run once any run has one (a run without gets +inf)."""
    bound = next((c.target_kl for c in configs if c.target_kl is not None), None)
    return base if base.target_kl is not None or bound is None else base.replace(target_kl=bound)
