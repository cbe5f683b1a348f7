"""Running observation statistics against numpy over the concatenated data."""

import numpy as np

from ppo_jax.normalize import RunningStats, normalize, update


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

    from ppo_jax.trainer import scale_rewards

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
