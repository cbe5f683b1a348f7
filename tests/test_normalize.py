"""Running observation statistics against numpy over the concatenated data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, PartitionSpec

from ppo_jax.core.normalize import MIN_COUNT, OUTLIER_FACTOR, RunningStats, normalize, update


def merge_every_finite_row(stats, batch):
    """The update before the validity bounds: only rows with a non-finite entry were left out
    (kept here as the reference of the bit-for-bit test and the negative control)."""
    x = batch.reshape(-1, batch.shape[-1]).astype(jnp.float32)
    finite = jnp.all(jnp.isfinite(x), axis=1, keepdims=True)
    x = jnp.where(finite, x, 0.0)
    n = jnp.sum(finite, dtype=jnp.float32)
    safe_n = jnp.maximum(n, 1.0)
    batch_mean = jnp.sum(x, 0) / safe_n
    batch_m2 = jnp.sum(jnp.where(finite, jnp.square(x - batch_mean), 0.0), 0)
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / jnp.maximum(total, 1.0))
    m2 = stats.m2 + batch_m2 + jnp.square(delta) * stats.count * n / jnp.maximum(total, 1.0)
    return RunningStats(mean, m2, total)


def assert_stats_equal(a, b):
    for x, y in zip((a.mean, a.m2, a.count), (b.mean, b.m2, b.count), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_welford_matches_numpy_over_batches():
    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, size=(n, 5)).astype(np.float32) for n in (7, 1, 64, 13)]
    stats = RunningStats.create(5)
    for b in batches:
        stats = update(stats, b)
    data = np.concatenate(batches)
    np.testing.assert_allclose(stats.mean, data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.var, data.var(0), rtol=1e-4)
    assert float(stats.count) == len(data)
    z = normalize(stats, data)
    np.testing.assert_allclose(np.asarray(z).mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(z).std(0), 1.0, rtol=1e-3)


def test_fresh_stats_are_identity_and_output_is_clipped():
    stats = RunningStats.create(2)
    x = np.array([[0.5, -3.0]], np.float32)
    np.testing.assert_allclose(normalize(stats, x), x)
    np.testing.assert_allclose(normalize(stats, np.array([[50.0, -50.0]]), clip=10.0), [[10.0, -10.0]])


def test_non_finite_observations_are_left_out():
    """Rows with a NaN or inf anywhere do not enter the statistics; the rest do, exactly as
    if the bad rows had never been there; a batch of nothing but bad rows changes nothing."""
    rng = np.random.default_rng(2)
    good = rng.normal(-2.0, 4.0, size=(50, 3)).astype(np.float32)
    batch = good.copy()
    batch[[3, 17, 40], [0, 2, 1]] = [np.nan, np.inf, -np.inf]
    stats = update(update(RunningStats.create(3), good[:10]), batch)
    kept = np.concatenate([good[:10], np.delete(good, [3, 17, 40], axis=0)]).astype(np.float64)
    assert float(stats.count) == len(kept)
    np.testing.assert_allclose(stats.mean, kept.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.var, kept.var(0), rtol=1e-4)
    same = update(stats, np.full((4, 3), np.nan, np.float32))
    for a, b in zip((same.mean, same.m2, same.count), (stats.mean, stats.m2, stats.count), strict=True):
        np.testing.assert_array_equal(a, b)
    empty = update(RunningStats.create(3), np.full((2, 3), np.inf, np.float32))
    assert float(empty.count) == 0 and np.isfinite(empty.mean).all() and np.isfinite(empty.var).all()


def test_reward_scaling_matches_a_numpy_discounted_return_loop():
    """``normalize_rewards``: rewards divided by the std of every discounted return seen,
    each env's return restarting after its episode ends, carried across rollouts."""
    import jax.numpy as jnp

    from ppo_jax.core.trainer import scale_rewards

    rng = np.random.default_rng(4)
    T, B, gamma = 16, 5, 0.9
    stats, g = RunningStats.create(1), jnp.zeros(B)
    seen, g_ref = [], np.zeros(B)
    for _ in range(3):  # three rollouts
        reward = rng.normal(2.0, 3.0, (T, B)).astype(np.float32)
        done = rng.random((T, B)) < 0.15
        scaled, stats, g = scale_rewards(jnp.asarray(reward), jnp.asarray(done), stats, g, jnp.float32(gamma))
        for t in range(T):
            g_ref = g_ref * gamma + reward[t]
            seen.append(g_ref.copy())
            g_ref = np.where(done[t], 0.0, g_ref)
        np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-5)
        std = np.std(np.concatenate(seen))
        np.testing.assert_allclose(scaled, reward / std, rtol=1e-4)


def test_ordinary_data_is_merged_bit_for_bit_as_before():
    """Where no row is left out, the numbers are those of the update before the validity
    bounds, bit for bit, eagerly and compiled (the training results are pinned to them)."""
    rng = np.random.default_rng(5)
    new_jit, old_jit = jax.jit(update), jax.jit(merge_every_finite_row)
    shapes = [(32, 8, 6), (32, 8, 6), (7, 6), (32, 8, 6), (1, 6), (256, 6)]
    new = old = new_c = old_c = RunningStats.create(6)
    for i, shape in enumerate(shapes):
        # heavy-tailed (Student t, 2 degrees of freedom), offset and scaled per dimension
        b = (rng.standard_t(2, shape) * np.geomspace(1e-3, 1e3, 6) + np.arange(6) * 10.0 * i).astype(np.float32)
        new, old = update(new, b), merge_every_finite_row(old, b)
        new_c, old_c = new_jit(new_c, b), old_jit(old_c, b)
        assert_stats_equal(new, old)
        assert_stats_equal(new_c, old_c)
    assert float(new.count) == sum(np.prod(s[:-1]) for s in shapes)
    returns = RunningStats.create(1)  # the discounted-return statistics: [T, B, 1] batches
    for _ in range(3):
        g = rng.normal(50.0, 20.0, (64, 8, 1)).astype(np.float32)
        assert_stats_equal(new_jit(returns, g), old_jit(returns, g))
        returns = update(returns, g)


def stream_with_spikes():
    """Ordinary batches, then a batch with a 1e20 entry (beyond mjMAXVAL; its square overflows
    float32) and, once the statistics hold enough rows, one with a finite 1e9 entry.
    Returns the batches and the ordinary rows."""
    rng = np.random.default_rng(3)
    loc, scale = [0.0, 5.0, -2.0, 0.0], [1.0, 0.1, 3.0, 1e-3]
    batches = [rng.normal(loc, scale, size=(64, 4)).astype(np.float32) for _ in range(6)]
    batches[4][40, 3] = 5.0  # 5000 std, but within 1e3 x max(std, |mean|, 1): ordinary, admitted
    spiked = [b.copy() for b in batches]
    spiked[1][10, 0] = 1e20  # a blown-up environment
    spiked[4][33, 2] = 1e9  # a finite spike in a dimension of order 1 (std 3)
    batches[1], batches[4] = np.delete(batches[1], 10, 0), np.delete(batches[4], 33, 0)
    return spiked, np.concatenate(batches).astype(np.float64)


def test_rows_beyond_the_validity_bounds_are_left_out():
    """The 1e20 row and the 1e9 row are left out; mean and variance are numpy's over the
    admitted rows, finite, and normalising the ordinary rows gives them unit scale."""
    spiked, ordinary = stream_with_spikes()
    stats = RunningStats.create(4)
    for b in spiked:
        stats = update(stats, b)
    assert float(stats.count) == len(ordinary) == 6 * 64 - 2
    assert np.isfinite(stats.mean).all() and np.isfinite(stats.var).all()
    np.testing.assert_allclose(stats.mean, ordinary.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats.var, ordinary.var(0), rtol=1e-4)
    z = np.asarray(normalize(stats, ordinary.astype(np.float32)))
    np.testing.assert_allclose(z[:, :3].std(0), 1.0, rtol=1e-3)  # (dimension 3's 5.0 is clipped at 10)


def test_negative_control_the_finite_rule_alone_is_poisoned():
    """On the same stream, leaving out only non-finite rows (the old rule) poisons the
    statistics: the 1e20 entry's square overflows float32 to inf, which zeroes that dimension
    after normalising, and the 1e9 entry inflates its dimension's variance a billionfold."""
    spiked, ordinary = stream_with_spikes()
    old = RunningStats.create(4)
    for b in spiked:
        old = merge_every_finite_row(old, b)
    everything = np.concatenate(spiked).astype(np.float64)
    assert float(old.count) == len(everything)
    assert not np.isfinite(old.var[0])  # overflowed
    np.testing.assert_array_equal(np.asarray(normalize(old, ordinary.astype(np.float32)))[:, 0], 0.0)
    assert old.var[2] > 1e9 * ordinary.var(0)[2]
    assert everything.var(0)[0] > 1e30 * ordinary.var(0)[0]  # the statistics over all rows differ wildly
    assert everything.var(0)[2] > 1e9 * ordinary.var(0)[2]


def test_a_growing_scale_is_tracked():
    """A dimension whose values grow 10x every 3 batches (from order 1 to 1e9 over 30 batches),
    one that grows 100x in one batch, and one that jumps 1e5x at once in a whole batch (beyond
    the outlier bound, but in most of the batch's rows: a moved scale, so the bound is lifted):
    none is frozen, every row is admitted and the statistics are numpy's over all of them."""
    rng = np.random.default_rng(6)
    stats, seen = RunningStats.create(3), []
    for i in range(30):
        b = rng.normal(1.0, 0.5, (64, 3))
        b[:, 0] *= 10.0 ** (i // 3)
        b[:, 1] *= 100.0 if i >= 15 else 1.0
        b[:, 2] *= 1e5 if i >= 20 else 1.0
        b = b.astype(np.float32)
        if i == 20:  # the jump of dimension 2 meets the outlier bound in most rows
            bound = OUTLIER_FACTOR * max(float(stats.std[2]), abs(float(stats.mean[2])), 1.0)
            assert (np.abs(b[:, 2] - stats.mean[2]) > bound).mean() > 0.5
        seen.append(b)
        stats = update(stats, b)
        data = np.concatenate(seen).astype(np.float64)
        assert float(stats.count) == len(data)
        np.testing.assert_allclose(stats.mean, data.mean(0), rtol=1e-4)
        np.testing.assert_allclose(stats.var, data.var(0), rtol=1e-3)


def test_a_minority_beyond_the_bound_is_left_out_and_the_bound_waits_for_enough_rows():
    """A few rows (here 3 of 64) beyond the bound are outliers, not a moved scale; before
    ``MIN_COUNT`` rows the bound is not applied (only non-finite and beyond-mjMAXVAL rows are left out)."""
    rng = np.random.default_rng(7)
    first = rng.normal(0.0, 1.0, (int(MIN_COUNT) - 1, 2)).astype(np.float32)
    early = rng.normal(0.0, 1.0, (1, 2)).astype(np.float32) + np.float32([1e6, 0.0])
    stats = update(update(RunningStats.create(2), first), early)
    assert float(stats.count) == MIN_COUNT  # admitted: too few rows to judge it by
    stats = update(RunningStats.create(2), np.concatenate([first, first[:1]]))
    batch = rng.normal(0.0, 1.0, (64, 2)).astype(np.float32)
    batch[[5, 6, 50], 1] = [1e5, -1e5, 3e4]
    after = update(stats, batch)
    kept = np.concatenate([first, first[:1], np.delete(batch, [5, 6, 50], 0)]).astype(np.float64)
    assert float(after.count) == len(kept)
    np.testing.assert_allclose(after.mean, kept.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(after.var, kept.var(0), rtol=1e-4)


@pytest.mark.skipif(jax.local_device_count() < 2, reason="needs two host devices")
def test_every_device_applies_the_same_bounds():
    """Inside ``shard_map``, a spike on one device is left out, and a dimension that moved in
    most rows of the union (all of one device's rows, some of the other's) is admitted on
    both: the result is that of one device updating with the whole batch."""
    rng = np.random.default_rng(8)
    stats = update(RunningStats.create(2), rng.normal(0.0, 1.0, (200, 2)).astype(np.float32))
    halves = rng.normal(0.0, 1.0, (2, 40, 2)).astype(np.float32)
    halves[0, 7, 0] = 1e8  # a spike on device 0
    halves[0, :, 1] += 1e6  # dimension 1 moved: in all of device 0's rows...
    halves[1, :5, 1] += 1e6  # ... and in 5 of device 1's (45 of 80 rows in all)
    mesh = Mesh(np.array(jax.local_devices()[:2]), ("d",))
    merged = jax.jit(
        jax.shard_map(
            lambda s, x: update(s, x[0], "d"),
            mesh=mesh,
            in_specs=(PartitionSpec(), PartitionSpec("d")),
            out_specs=PartitionSpec(),
            check_vma=False,
        )
    )(stats, halves)
    whole = update(stats, halves.reshape(-1, 2))
    assert float(merged.count) == float(whole.count) == 200 + 80 - 1
    np.testing.assert_allclose(merged.mean, whole.mean, rtol=1e-6)
    np.testing.assert_allclose(merged.m2, whole.m2, rtol=1e-5)
