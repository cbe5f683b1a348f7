"""Generalised advantage estimation with termination vs truncation."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _as_bool(flags: jax.Array) -> jax.Array:
    """``flags`` as bools: a bool array as it is, numbers (0/1 floats or ints) ``!= 0``."""
    flags = jnp.asarray(flags)
    return flags if flags.dtype == jnp.bool_ else flags != 0


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    gamma: float | jax.Array,
    gae_lambda: float | jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """GAE(lambda) over a rollout; every array is ``[T, B]``.

    Args:
      rewards: ``r_t``.
      values: ``V(s_t)``.
      next_values: value of the observation that followed step ``t``; at a
        truncation, of the real final observation (not the reset one).
      terminated: the episode ended in a terminal state at step ``t``.
      truncated: the episode was cut (time limit) at step ``t``. Both flags may be
        bools or numbers (float or int 0/1, as Brax and most RL code store dones):
        any non-zero value is true.
      gamma, gae_lambda: discount and GAE lambda (may be traced).

    Returns:
      ``(advantages, returns)`` with
      ``delta_t = r_t + gamma next_values_t - values_t`` (``r_t - values_t`` where
      ``terminated_t``), ``A_t = delta_t + gamma lambda A_{t+1}`` (``delta_t`` where the
      episode ended, ``A_T = 0`` beyond the last step) and ``returns = advantages + values``.
      What ends an episode is selected away (``where``), not multiplied by zero, so a
      non-finite value at a termination does not reach any advantage.
    """
    terminated, truncated = _as_bool(terminated), _as_bool(truncated)
    done = terminated | truncated
    deltas = rewards + gamma * jnp.where(terminated, 0.0, next_values) - values

    def backward(next_adv: jax.Array, xs: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        delta, ends = xs
        adv = delta + gamma * gae_lambda * jnp.where(ends, 0.0, next_adv)
        return adv, adv

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(deltas[0]), (deltas, done), reverse=True)
    return advantages, advantages + values
