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
