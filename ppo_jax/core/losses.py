"""Loss terms of PPO, A2C and TRPO; pure functions of arrays.

Each returns ``(loss, metrics)``; shapes are ``[N]`` per sample unless said.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def normalize_advantages(advantages: jax.Array, eps: float = 1e-8, axis_name: str | None = None) -> jax.Array:
    """Zero mean, unit standard deviation along the last axis: over all entries of
    ``[N]``, over each row of ``[M, N]`` (e.g. PPO's minibatches, one collective pair for
    all of them). With ``axis_name`` (inside ``shard_map``): over the entries of every
    device, all of the same size."""
    mean = advantages.mean(axis=-1, keepdims=True)
    if axis_name is not None:
        mean = jax.lax.pmean(mean, axis_name)
    var = jnp.square(advantages - mean).mean(axis=-1, keepdims=True)
    if axis_name is not None:
        var = jax.lax.pmean(var, axis_name)
    return (advantages - mean) / (jnp.sqrt(var) + eps)


def clipped_surrogate(
    log_prob: jax.Array, old_log_prob: jax.Array, advantages: jax.Array, clip_eps: float | jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """PPO's clipped policy loss ``-mean(min(rho A, clip(rho, 1-eps, 1+eps) A))``.

    Also reports ``approx_kl`` (the low-variance estimator
    ``mean((rho - 1) - log rho)`` of KL(old || new)) and ``clip_fraction``
    (share of samples whose gradient the clip turns off).
    """
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    loss = -jnp.mean(jnp.minimum(unclipped, clipped))
    metrics = {
        "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
        "clip_fraction": jnp.mean((clipped < unclipped).astype(jnp.float32)),
        "ratio": jnp.mean(ratio),
    }
    return loss, metrics


def value_loss(
    values: jax.Array,
    returns: jax.Array,
    old_values: jax.Array | None = None,
    clip_eps: float | jax.Array | None = None,
) -> jax.Array:
    """``0.5 mean((V - R)^2)``; with ``old_values`` and ``clip_eps``, PPO's clipped
    variant ``0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2))``."""
    err = jnp.square(values - returns)
    if old_values is not None and clip_eps is not None:
        clipped = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
        err = jnp.maximum(err, jnp.square(clipped - returns))
    return 0.5 * jnp.mean(err)


def ppo_loss(
    log_prob: jax.Array,
    old_log_prob: jax.Array,
    advantages: jax.Array,
    values: jax.Array,
    old_values: jax.Array,
    returns: jax.Array,
    entropy: jax.Array,
    clip_eps: float | jax.Array,
    vf_coef: float | jax.Array,
    ent_coef: float | jax.Array,
    clip_value: bool = False,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The quantity PPO *minimises*: ``-(L_CLIP - c1 L_VF + c2 H)``.

    ``advantages`` are used as given (normalise them before, if wanted).
    """
    pg_loss, metrics = clipped_surrogate(log_prob, old_log_prob, advantages, clip_eps)
    v_loss = value_loss(values, returns, old_values if clip_value else None, clip_eps if clip_value else None)
    ent = jnp.mean(entropy)
    total = pg_loss + vf_coef * v_loss - ent_coef * ent
    metrics = {**metrics, "policy_loss": pg_loss, "value_loss": v_loss, "entropy": ent, "loss": total}
    return total, metrics


def a2c_loss(
    log_prob: jax.Array,
    advantages: jax.Array,
    values: jax.Array,
    returns: jax.Array,
    entropy: jax.Array,
    vf_coef: float | jax.Array,
    ent_coef: float | jax.Array,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """A2C's loss as Stable-Baselines3 writes it:
    ``-mean(A log pi(a|s)) + c1 mean((R - V)^2) - c2 mean(H)``.

    The value term is the plain mean squared error (no one-half, unlike
    :func:`value_loss`); ``advantages`` are used as given.
    """
    pg_loss = -jnp.mean(advantages * log_prob)
    v_loss = jnp.mean(jnp.square(returns - values))
    ent = jnp.mean(entropy)
    total = pg_loss + vf_coef * v_loss - ent_coef * ent
    return total, {"policy_loss": pg_loss, "value_loss": v_loss, "entropy": ent, "loss": total}


def gaussian_kl(mean_p: jax.Array, log_std_p: jax.Array, mean_q: jax.Array, log_std_q: jax.Array) -> jax.Array:
    """``KL(p || q)`` of two diagonal Gaussians, summed over the last axis."""
    var_p, var_q = jnp.exp(2.0 * log_std_p), jnp.exp(2.0 * log_std_q)
    return jnp.sum(log_std_q - log_std_p + (var_p + jnp.square(mean_p - mean_q)) / (2.0 * var_q) - 0.5, axis=-1)
