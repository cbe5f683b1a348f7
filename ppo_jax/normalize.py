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

    Observations with a non-finite entry are left out (a blown-up environment
    cannot poison the statistics); a batch with none left changes nothing.
    With ``axis_name`` (inside ``shard_map``), the batch is the union of every
    device's ``batch`` along that mesh axis, and every device gets the same result.
    """
    x = batch.reshape(-1, batch.shape[-1]).astype(jnp.float32)
    finite = jnp.all(jnp.isfinite(x), axis=1, keepdims=True)
    x = jnp.where(finite, x, 0.0)
    total_of = (lambda v: jax.lax.psum(v, axis_name)) if axis_name is not None else (lambda v: v)  # noqa: E731
    n = total_of(jnp.sum(finite, dtype=jnp.float32))
    safe_n = jnp.maximum(n, 1.0)
    batch_mean = total_of(jnp.sum(x, 0)) / safe_n
    batch_m2 = total_of(jnp.sum(jnp.where(finite, jnp.square(x - batch_mean), 0.0), 0))
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / jnp.maximum(total, 1.0))
    m2 = stats.m2 + batch_m2 + jnp.square(delta) * stats.count * n / jnp.maximum(total, 1.0)
    return RunningStats(mean, m2, total)


def normalize(stats: RunningStats, obs: jax.Array, clip: float = 10.0) -> jax.Array:
    """``(obs - mean) / std`` clipped to ``[-clip, clip]``; std floored at 1e-4."""
    z = (obs - stats.mean) / jnp.maximum(stats.std, 1e-4)
    return jnp.clip(z, -clip, clip)
