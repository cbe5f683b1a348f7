"""A2C (Mnih et al. 2016) as Stable-Baselines3 defines it: one gradient step per
rollout on ``-mean(A log pi) + c1 mean((R - V)^2) - c2 H`` over the whole batch,
global-norm clipping, then RMSprop (PyTorch's: ``eps`` outside the root, no
momentum, no centring).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import optax
from flax import struct

from ppo_jax.algos import base
from ppo_jax.algos.base import Context, Learner, Params, Samples
from ppo_jax.algos.fields import check_fraction, check_positive, setting
from ppo_jax.core import losses
from ppo_jax.core.normalize import RunningStats


@dataclasses.dataclass(frozen=True)
class ConfigFields:
    """The config fields only A2C reads (``None`` until the config takes :data:`DEFAULTS`)."""

    rmsprop_alpha: float | None = setting(None, kind="traced")
    """a2c: RMSprop's smoothing constant (0.99)."""
    rmsprop_eps: float | None = setting(None, kind="static")
    """a2c: RMSprop epsilon, added to the root of the mean square (1e-5)."""


#: The config fields A2C reads whose default is its own, at those defaults (SB3's ``A2C``).
DEFAULTS: dict[str, Any] = dict(
    unroll_length=5,
    learning_rate=7e-4,
    gae_lambda=1.0,
    normalize_advantages=False,
    vf_coef=0.5,
    ent_coef=0.0,
    max_grad_norm=0.5,
    rmsprop_alpha=0.99,
    rmsprop_eps=1e-5,
)


def check(cfg: Any) -> None:
    """A2C's own settings."""
    check_fraction(cfg, "rmsprop_alpha", DEFAULTS["rmsprop_alpha"])
    check_positive(cfg, "rmsprop_eps", DEFAULTS["rmsprop_eps"])


@struct.dataclass
class TracedParams(base.TracedParams):
    vf_coef: jax.Array
    ent_coef: jax.Array
    max_grad_norm: jax.Array
    rmsprop_alpha: jax.Array


def optimizer(max_grad_norm: jax.Array, alpha: jax.Array, eps: float) -> optax.GradientTransformation:
    """Global-norm clipping, then ``g / (sqrt(v) + eps)`` with ``v <- alpha v + (1 - alpha) g^2``
    (``v`` starts at 0); the step size is applied by the caller."""
    return optax.chain(
        optax.clip_by_global_norm(max_grad_norm), optax.scale_by_rms(decay=alpha, eps=eps, eps_in_sqrt=False)
    )


def loss(ctx: Context, params: Params, samples: Samples, stats: RunningStats, hp: TracedParams):
    mean, log_std = ctx.policy(params["policy"], stats, samples.obs)
    adv = samples.advantage
    if ctx.cfg.normalize_advantages:
        adv = losses.normalize_advantages(adv, axis_name=ctx.axis)
    return losses.a2c_loss(
        log_prob=ctx.networks.box.log_prob(mean, log_std, samples.raw_action),
        advantages=adv,
        values=ctx.value(params["value"], stats, samples.obs),
        returns=samples.ret,
        entropy=ctx.networks.box.entropy(log_std),
        vf_coef=hp.vf_coef,
        ent_coef=hp.ent_coef,
    )


def make_learner(ctx: Context) -> Learner:
    eps = ctx.cfg.rmsprop_eps

    def update(params: Params, opt_state, samples: Samples, stats, hp: TracedParams, lr, key):
        del key  # one step on the whole batch: nothing to shuffle
        (_, metrics), grads = jax.value_and_grad(lambda p: loss(ctx, p, samples, stats, hp), has_aux=True)(params)
        grads, metrics = ctx.mean_over_devices((grads, metrics))  # one collective for both
        updates, opt_state = optimizer(hp.max_grad_norm, hp.rmsprop_alpha, eps).update(grads, opt_state, params)
        params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
        return params, opt_state, {**metrics, "grad_norm": optax.global_norm(grads)}

    # The threshold and alpha only enter `update`; the state (zero mean squares) does not depend on them.
    return Learner(init=lambda params: optimizer(1.0, 0.99, eps).init(params), update=update)


#: What to try when an A2C run's losses or parameters become non-finite.
DIVERGENCE_ADVICE = "a lower --learning-rate, a lower --max-grad-norm, or --reward-scale below 1"


def program_config(base: Any, configs: Sequence[Any]) -> Any:
    """The config the one compiled program of ``configs`` is built from: ``base`` (no traced
    setting of A2C shapes the program)."""
    return base
