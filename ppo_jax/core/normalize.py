"""Running observation statistics (Chan et al.'s parallel Welford update), pure."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.base import MAXVAL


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


#: Once the statistics hold ``MIN_COUNT`` rows, a row with an entry more than
#: ``OUTLIER_FACTOR * max(std, |mean|, 1)`` from its dimension's running mean is left out
#: (see :func:`update`) ...
OUTLIER_FACTOR = 1e3
MIN_COUNT = 100.0
#: ... except in a dimension where more than this fraction of the batch's rows lie beyond
#: that bound: there the dimension's scale moved, and its bound is lifted for the batch.
MOVED_FRACTION = 0.5


def update(stats: RunningStats, batch: jax.Array, axis_name: str | None = None) -> RunningStats:
    """Merges a batch ``[..., D]`` into ``stats`` (exact, order independent up to rounding),
    leaving out the rows that would poison them; a batch with none left changes nothing.

    A row is left out when an entry is non-finite or beyond ``envs.base.MAXVAL`` (a blown-up
    environment; every admitted square then fits float32), or, once ``stats`` holds
    :data:`MIN_COUNT` rows, when an entry lies more than :data:`OUTLIER_FACTOR` times
    ``max(std, |mean|, 1)`` from its dimension's running mean (by Chebyshev at most a 1e-6
    share of any distribution lies that far out). Where most of a batch's rows lie beyond that
    bound (:data:`MOVED_FRACTION`) the dimension's scale moved, and the bound is lifted there
    for the batch. With ``axis_name`` (inside ``shard_map``) the batch is the union of every
    device's along that axis, and every device gets the same result.
    """
    x = batch.reshape(-1, batch.shape[-1]).astype(jnp.float32)
    total_of = (lambda v: jax.lax.psum(v, axis_name)) if axis_name is not None else (lambda v: v)  # noqa: E731
    valid = jnp.all(jnp.abs(x) <= MAXVAL, axis=1, keepdims=True)  # NaN and +-inf fail it too
    scale = jnp.maximum(jnp.maximum(stats.std, jnp.abs(stats.mean)), 1.0)
    far = valid & (jnp.abs(x - stats.mean) > OUTLIER_FACTOR * scale) & (stats.count >= MIN_COUNT)  # [N, D]
    counts = total_of(jnp.append(jnp.sum(far, 0, dtype=jnp.float32), jnp.float32(x.shape[0])))
    moved = counts[:-1] > MOVED_FRACTION * counts[-1]  # [D]: beyond the bound in most of the batch's rows
    admitted = valid & ~jnp.any(far & ~moved, axis=1, keepdims=True)
    x = jnp.where(admitted, x, 0.0)
    n = total_of(jnp.sum(admitted, dtype=jnp.float32))
    safe_n = jnp.maximum(n, 1.0)
    batch_mean = total_of(jnp.sum(x, 0)) / safe_n
    batch_m2 = total_of(jnp.sum(jnp.where(admitted, jnp.square(x - batch_mean), 0.0), 0))
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / jnp.maximum(total, 1.0))
    m2 = stats.m2 + batch_m2 + jnp.square(delta) * stats.count * n / jnp.maximum(total, 1.0)
    return RunningStats(mean, m2, total)


def normalize(stats: RunningStats, obs: jax.Array, clip: float = 10.0) -> jax.Array:
    """``(obs - mean) / std`` clipped to ``[-clip, clip]``; std floored at 1e-4."""
    z = (obs - stats.mean) / jnp.maximum(stats.std, 1e-4)
    return jnp.clip(z, -clip, clip)


def scale_rewards(
    reward: jax.Array,
    done: jax.Array,
    stats: RunningStats,
    discounted_return: jax.Array,
    gamma: jax.Array,
    clip: jax.Array | float = jnp.inf,
    axis: str | None = None,
) -> tuple[jax.Array, RunningStats, jax.Array]:
    """Rewards ``[T, B]`` divided by the running standard deviation of the discounted
    return and clipped to ``[-clip, clip]`` (SB3's ``VecNormalize(norm_reward=True)``,
    ``clip_reward=10``; Gymnasium's ``NormalizeReward`` does not clip), so value targets
    are of order one whatever the task's reward scale.

    Each env's return ``G <- gamma G + r`` restarts after its episode ends (``done``);
    every ``G`` of the rollout joins ``stats`` before the rollout is scaled.
    Returns ``(scaled rewards, stats, each env's G after the rollout)``.
    """

    def step(g: jax.Array, x: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        r, d = x
        g = g * gamma + r
        return jnp.where(d, 0.0, g), g

    discounted_return, seen = jax.lax.scan(step, discounted_return, (reward, done))
    stats = update(stats, seen[..., None], axis)
    return jnp.clip(reward / jnp.sqrt(stats.var[0] + 1e-8), -clip, clip), stats, discounted_return
