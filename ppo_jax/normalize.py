"""Running observation statistics (Chan et al.'s parallel Welford update), pure."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningStats:
    """Mean and variance of everything seen so far.

    ``count`` is a float32 so it cannot overflow; it starts at a tiny value so
    that a never-updated normaliser is the identity-like ``(x - 0) / 1``.
    """

    mean: jax.Array  # [D]
    m2: jax.Array  # [D] sum of squared deviations
    count: jax.Array  # []

    @classmethod
    def create(cls, size: int) -> RunningStats:
        return cls(jnp.zeros(size, jnp.float32), jnp.zeros(size, jnp.float32), jnp.zeros((), jnp.float32))

    @property
    def var(self) -> jax.Array:
        return jnp.where(self.count > 1, self.m2 / jnp.maximum(self.count, 1.0), 1.0)

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.var)


def update(stats: RunningStats, batch: jax.Array, axis_name: str | None = None) -> RunningStats:
    """Merges a batch ``[..., D]`` into ``stats`` (exact, order independent up to rounding).

    With ``axis_name`` (inside ``shard_map``), the batch is the union of every
    device's ``batch`` along that mesh axis, all of the same size, and every
    device gets the same result.
    """
    x = batch.reshape(-1, batch.shape[-1]).astype(jnp.float32)
    n = jnp.asarray(x.shape[0], jnp.float32)
    batch_mean = x.mean(0)
    if axis_name is not None:
        batch_mean = jax.lax.pmean(batch_mean, axis_name)
        n = jax.lax.psum(n, axis_name)
    batch_m2 = jnp.sum(jnp.square(x - batch_mean), 0)
    if axis_name is not None:
        batch_m2 = jax.lax.psum(batch_m2, axis_name)
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / total)
    m2 = stats.m2 + batch_m2 + jnp.square(delta) * stats.count * n / total
    return RunningStats(mean, m2, total)


def normalize(stats: RunningStats, obs: jax.Array, clip: float = 10.0) -> jax.Array:
    """``(obs - mean) / std`` clipped to ``[-clip, clip]``; std floored at 1e-4."""
    z = (obs - stats.mean) / jnp.maximum(stats.std, 1e-4)
    return jnp.clip(z, -clip, clip)
