"""TRPO (Schulman et al. 2015) as sb3-contrib's ``TRPO`` computes it.

The policy takes one step per rollout: the natural gradient ``F^-1 g`` of the
surrogate ``mean(A pi/pi_old)`` by ``cg_max_steps`` conjugate-gradient steps on
``(F + cg_damping I) v`` products, scaled so the quadratic model of the KL
reaches ``target_kl`` (``sqrt(2 target_kl / s^T (F + cg_damping I) s)``), then
shrunk by ``line_search_shrink`` until the step keeps ``KL < target_kl``
(strictly) and improves the surrogate (strictly; at most ``line_search_steps``
tries; none accepted leaves the policy as it was). The value function is then
fitted by Adam: ``update_epochs`` epochs of ``num_minibatches`` minibatches of
the squared error to the GAE returns. Everything runs inside the compiled
iteration, as fixed-trip loops.

Which KL ``kl_reduction`` bounds, and where this differs from sb3-contrib:
docs/USAGE.md, "TRPO as computed here".
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any, Literal

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from ppo_jax.algos import base
from ppo_jax.algos.base import Context, Learner, Params, Samples
from ppo_jax.algos.fields import check_fraction, check_non_negative, check_positive_int, need, setting
from ppo_jax.core import losses
from ppo_jax.core.normalize import RunningStats

KLReduction = Literal["mean", "sum"]


@dataclasses.dataclass(frozen=True)
class ConfigFields:
    """The config fields only TRPO reads (``None`` until the config takes :data:`DEFAULTS`)."""

    cg_max_steps: int | None = setting(None, kind="static")
    """trpo: conjugate-gradient steps toward the natural gradient (15)."""
    cg_damping: float | None = setting(None, kind="traced")
    """trpo: damping added to the Fisher matrix (0.1)."""
    line_search_shrink: float | None = setting(None, kind="traced")
    """trpo: factor the step shrinks by at each line-search try (0.8)."""
    line_search_steps: int | None = setting(None, kind="static")
    """trpo: line-search tries before the step is rejected (10)."""
    kl_reduction: KLReduction | None = setting(None, kind="static")
    """trpo: how the trust region's KL (a mean over the samples) treats the action dimensions:
    ``mean`` averages over them too (sb3-contrib's: the Gaussian's KL divided by the action
    size), ``sum`` sums them (the TRPO paper's: the whole Gaussian's KL); default ``mean``."""


#: The config fields TRPO reads whose default is its own, at those defaults (sb3-contrib's
#: ``TRPO``; the value function's minibatches are 128 transitions of the default 256 x 32 batch).
DEFAULTS: dict[str, Any] = dict(
    unroll_length=32,
    num_minibatches=64,
    update_epochs=10,
    learning_rate=1e-3,
    gae_lambda=0.95,
    normalize_advantages=True,
    target_kl=0.01,
    adam_eps=1e-5,
    cg_max_steps=15,
    cg_damping=0.1,
    line_search_shrink=0.8,
    line_search_steps=10,
    kl_reduction="mean",
)


def check(cfg: Any) -> None:
    """TRPO's own settings, and ``target_kl``, which TRPO needs as its trust region's bound."""
    for name in ("cg_max_steps", "line_search_steps"):
        check_positive_int(cfg, name)
    check_non_negative(cfg, "cg_damping", DEFAULTS["cg_damping"])
    check_fraction(cfg, "line_search_shrink", DEFAULTS["line_search_shrink"])
    need(
        cfg.target_kl is not None and cfg.target_kl > 0,
        f"target_kl={cfg.target_kl} is TRPO's KL bound and must be > 0, e.g. {DEFAULTS['target_kl']}",
    )
    need(
        cfg.kl_reduction in ("mean", "sum"),
        f"kl_reduction={cfg.kl_reduction!r} must be 'mean' (sb3-contrib's: the KL averaged over the action "
        "dimensions too) or 'sum' (the TRPO paper's: summed over them)",
    )


@struct.dataclass
class TracedParams(base.TracedParams):
    target_kl: jax.Array
    cg_damping: jax.Array
    line_search_shrink: jax.Array


Vector = jax.Array  # float32[P]: the policy's parameters, flattened


def conjugate_gradient(
    matvec: Callable[[Vector], Vector], b: Vector, steps: int, tol: float = 1e-10
) -> tuple[Vector, jax.Array]:
    """``x ~ A^-1 b`` by ``steps`` conjugate-gradient steps from ``x = 0`` (``A``
    symmetric positive definite, given as ``matvec``); stops early (masked) once
    ``|r|^2 < tol``. Returns ``x`` and ``|b - A x|^2``."""

    def body(_, carry):
        x, r, p, rr, done = carry
        ap = matvec(p)
        alpha = rr / jnp.vdot(p, ap)
        x_new, r_new = x + alpha * p, r - alpha * ap
        rr_new = jnp.vdot(r_new, r_new)
        p_new = r_new + (rr_new / rr) * p
        keep = lambda old, new: jnp.where(done, old, new)
        return keep(x, x_new), keep(r, r_new), keep(p, p_new), keep(rr, rr_new), done | (rr_new < tol)

    rr0 = jnp.vdot(b, b)
    init = (jnp.zeros_like(b), b, b, rr0, rr0 < tol)
    x, _, _, rr, _ = jax.lax.fori_loop(0, steps, body, init)
    return x, rr


def kl_divisor(kl_reduction: KLReduction, action_size: int) -> int:
    """What the summed Gaussian KL is divided by: the action size for ``"mean"``
    (sb3-contrib's average over the action dimensions too), 1 for ``"sum"``."""
    if kl_reduction not in ("mean", "sum"):
        raise ValueError(f"kl_reduction={kl_reduction!r} must be 'mean' or 'sum'")
    return action_size if kl_reduction == "mean" else 1


def fisher_vector_product(
    distribution: Callable[[Vector], tuple[jax.Array, jax.Array]],
    theta: Vector,
    damping: jax.Array,
    mean_over_devices: Callable[[jax.Array], jax.Array] = lambda x: x,
    kl_reduction: KLReduction = "mean",
) -> Callable[[Vector], Vector]:
    """``v -> (F + damping I) v``, ``F`` the Hessian at ``theta`` of the trust
    region's KL, ``KL(pi || pi_theta)`` at ``pi = pi_theta`` averaged over the
    samples and, for ``kl_reduction="mean"``, over the ``A`` action dimensions:
    ``mean_i J_i^T M_i J_i / A`` (``/ 1`` for ``"sum"``) with ``J_i`` the Jacobian
    of sample ``i``'s ``(mean, log_std)`` and ``M = diag(1/sigma^2, 2)`` the
    Gaussian's Fisher matrix in those coordinates. The damping is added to that
    ``F``, as sb3-contrib does. ``mean_over_devices`` averages the product over devices."""
    (mu, log_std), jvp = jax.linearize(distribution, theta)
    _, vjp = jax.vjp(distribution, theta)
    count = mu.shape[0] * kl_divisor(kl_reduction, mu.shape[-1])  # samples (x dimensions) averaged over
    precision = jnp.exp(-2.0 * log_std)

    def fvp(v: Vector) -> Vector:
        d_mu, d_log_std = jvp(v)
        (g,) = vjp((precision * d_mu / count, 2.0 * d_log_std / count))
        return mean_over_devices(g) + damping * v

    return fvp


def line_search(
    objective: Callable[[Vector], jax.Array],
    kl: Callable[[Vector], jax.Array],
    theta: Vector,
    full_step: Vector,
    objective0: jax.Array,
    bound: jax.Array,
    shrink: jax.Array,
    steps: int,
) -> tuple[Vector, dict[str, jax.Array]]:
    """The first of ``theta + shrink^k full_step`` (``k = 0 .. steps-1``) with
    ``kl < bound`` and ``objective > objective0`` (both strict, as sb3-contrib);
    ``theta`` itself when none is.

    All tries are evaluated (one batched pass) and the first acceptable one taken.
    """
    coefs = shrink ** jnp.arange(steps, dtype=jnp.float32)
    candidates = theta + coefs[:, None] * full_step
    objs, kls = jax.vmap(lambda t: (objective(t), kl(t)))(candidates)
    ok = (kls < bound) & (objs > objective0) & jnp.isfinite(objs) & jnp.isfinite(kls)
    first, accepted = jnp.argmax(ok), ok.any()
    new = jnp.where(accepted, candidates[first], theta)
    return new, {
        "line_search_accepted": accepted.astype(jnp.float32),
        "step_fraction": jnp.where(accepted, coefs[first], 0.0),
        "kl": jnp.where(accepted, kls[first], 0.0),
        "surrogate_gain": jnp.where(accepted, objs[first] - objective0, 0.0),
    }


def policy_step(ctx: Context, policy_params: Any, samples: Samples, stats: RunningStats, hp: TracedParams):
    """The KL-constrained natural-gradient step of the policy."""
    box = ctx.networks.box
    adv = samples.advantage
    if ctx.cfg.normalize_advantages:
        adv = losses.normalize_advantages(adv, axis_name=ctx.axis)
    theta0, unravel = ravel_pytree(policy_params)
    distribution = lambda theta: ctx.policy(unravel(theta), stats, samples.obs)
    mean0, log_std0 = distribution(theta0)

    def local_objective(theta: Vector) -> jax.Array:
        mean, log_std = distribution(theta)
        return jnp.mean(adv * jnp.exp(box.log_prob(mean, log_std, samples.raw_action) - samples.log_prob))

    divisor = kl_divisor(ctx.cfg.kl_reduction, mean0.shape[-1])

    def kl(theta: Vector) -> jax.Array:  # KL(pi_theta || pi_old), sb3-contrib's order
        mean, log_std = distribution(theta)
        return ctx.mean_over_devices(jnp.mean(losses.gaussian_kl(mean, log_std, mean0, log_std0)) / divisor)

    objective0, grad = jax.value_and_grad(local_objective)(theta0)
    objective0, grad = ctx.mean_over_devices((objective0, grad))  # the whole batch's, on every device (one collective)
    fvp = fisher_vector_product(distribution, theta0, hp.cg_damping, ctx.mean_over_devices, ctx.cfg.kl_reduction)
    direction, residual = conjugate_gradient(fvp, grad, ctx.cfg.cg_max_steps)
    curvature = jnp.vdot(direction, fvp(direction))
    scale = jnp.sqrt(2.0 * hp.target_kl / curvature)
    scale = jnp.where((curvature > 0) & jnp.isfinite(scale), scale, 0.0)
    objective = lambda theta: ctx.mean_over_devices(local_objective(theta))
    theta, metrics = line_search(
        objective,
        kl,
        theta0,
        scale * direction,
        objective0,
        hp.target_kl,
        hp.line_search_shrink,
        ctx.cfg.line_search_steps,
    )
    metrics |= {
        "surrogate": objective0,
        "policy_grad_norm": jnp.linalg.norm(grad),
        "cg_residual": residual,
        "entropy": ctx.mean_over_devices(jnp.mean(box.entropy(log_std0))),
    }
    return unravel(theta), metrics


def value_step(ctx: Context, stats, lr, carry, mb: Samples):
    """One Adam step on ``mean((R - V)^2)`` over a minibatch (every device's share)."""
    value_params, opt_state = carry
    value_loss = lambda p: jnp.mean(jnp.square(mb.ret - ctx.value(p, stats, mb.obs)))
    loss, grads = jax.value_and_grad(value_loss)(value_params)
    loss, grads = ctx.mean_over_devices((loss, grads))  # one collective for both
    updates, opt_state = optax.scale_by_adam(eps=ctx.cfg.adam_eps).update(grads, opt_state, value_params)
    value_params = jax.tree.map(lambda p, u: p - lr * u, value_params, updates)
    return (value_params, opt_state), (loss, optax.global_norm(grads))


def fit_value(ctx: Context, value_params: Any, opt_state: Any, samples: Samples, stats, lr, key):
    """``update_epochs`` epochs of shuffled minibatches."""

    def one_epoch(carry, epoch_key):
        mbs = base.shuffled_minibatches(ctx, samples, epoch_key)
        return jax.lax.scan(functools.partial(value_step, ctx, stats, lr), carry, mbs)

    keys = jax.random.split(key, ctx.cfg.update_epochs)
    (value_params, opt_state), (losses_, norms) = jax.lax.scan(one_epoch, (value_params, opt_state), keys)
    return value_params, opt_state, {"value_loss": losses_.mean(), "value_grad_norm": norms.mean()}


def make_learner(ctx: Context) -> Learner:
    def update(params: Params, opt_state, samples: Samples, stats, hp: TracedParams, lr, key):
        policy_params, policy_metrics = policy_step(ctx, params["policy"], samples, stats, hp)
        value_params, opt_state, value_metrics = fit_value(ctx, params["value"], opt_state, samples, stats, lr, key)
        return {"policy": policy_params, "value": value_params}, opt_state, {**policy_metrics, **value_metrics}

    # Adam's state covers only the value function: the policy moves by the natural-gradient step.
    return Learner(init=lambda params: optax.scale_by_adam(eps=ctx.cfg.adam_eps).init(params["value"]), update=update)


#: What to try when a TRPO run's losses or parameters become non-finite.
DIVERGENCE_ADVICE = "a lower --target-kl, a lower --learning-rate (the value function's), or --reward-scale below 1"


def program_config(base: Any, configs: Sequence[Any]) -> Any:
    """The config the one compiled program of ``configs`` is built from: ``base`` (no traced
    setting of TRPO shapes the program)."""
    return base
