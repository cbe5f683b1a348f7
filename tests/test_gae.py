"""GAE against a plain Python loop over random rollouts."""

import jax
import numpy as np
import pytest

from ppo_jax.core.gae import compute_gae


def loop_gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    """The textbook recursion, one environment and one step at a time."""
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            bootstrap = 0.0 if terminated[t, b] else next_values[t, b]
            delta = rewards[t, b] + gamma * bootstrap - values[t, b]
            if terminated[t, b] or truncated[t, b] or t == T - 1:
                running = delta
            else:
                running = delta + gamma * lam * running
            adv[t, b] = running
    return adv, adv + values


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 1.0), (1.0, 0.0)])
def test_matches_python_loop(gamma, lam):
    rng = np.random.default_rng(0)
    T, B = 37, 6
    rewards = rng.normal(size=(T, B)).astype(np.float32)
    values = rng.normal(size=(T, B)).astype(np.float32)
    next_values = rng.normal(size=(T, B)).astype(np.float32)
    terminated = rng.random((T, B)) < 0.1
    truncated = (rng.random((T, B)) < 0.1) & ~terminated
    truncated[5, 0] = terminated[5, 0] = True  # both on one step: termination wins
    adv, ret = jax.jit(compute_gae)(rewards, values, next_values, terminated, truncated, gamma, lam)
    ref_adv, ref_ret = loop_gae(rewards, values, next_values, terminated, truncated, gamma, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_and_termination_does_not():
    # One env, two steps; step 0 ends an episode.
    r = np.array([[1.0], [1.0]], np.float32)
    v = np.zeros((2, 1), np.float32)
    nv = np.array([[10.0], [0.0]], np.float32)
    cut = np.array([[True], [False]])
    no = np.zeros((2, 1), bool)
    adv_trunc, _ = compute_gae(r, v, nv, no, cut, 0.5, 1.0)
    adv_term, _ = compute_gae(r, v, nv, cut, no, 0.5, 1.0)
    assert float(adv_trunc[0, 0]) == pytest.approx(1.0 + 0.5 * 10.0)  # bootstraps from the final obs
    assert float(adv_term[0, 0]) == pytest.approx(1.0)  # no bootstrap, nothing from step 1


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_value_at_a_termination_reaches_no_advantage(bad):
    """Where an episode terminates, the next value is not used: selected away, so a NaN or
    inf there (e.g. the value of a blown-up final state) leaves every advantage as without it."""
    rng = np.random.default_rng(1)
    T, B = 9, 3
    rewards, values = rng.normal(size=(2, T, B)).astype(np.float32)
    next_values = rng.normal(size=(T, B)).astype(np.float32)
    terminated = np.zeros((T, B), bool)
    terminated[4, :] = True
    truncated = np.zeros((T, B), bool)
    truncated[6, 1] = True
    poisoned = next_values.copy()
    poisoned[4, :] = bad
    adv, ret = compute_gae(rewards, values, poisoned, terminated, truncated, 0.99, 0.95)
    ref_adv, ref_ret = loop_gae(rewards, values, next_values, terminated, truncated, 0.99, 0.95)
    assert np.isfinite(adv).all() and np.isfinite(ret).all()
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int32, np.uint8])
def test_numeric_flags_give_the_bool_result(dtype):
    """Dones stored as 0/1 numbers (Brax and most RL code use floats) give exactly the result
    of the same flags as bools (eagerly and compiled), and that matches the loop reference."""
    rng = np.random.default_rng(2)
    T, B = 21, 4
    rewards, values, next_values = rng.normal(size=(3, T, B)).astype(np.float32)
    terminated = rng.random((T, B)) < 0.15
    truncated = (rng.random((T, B)) < 0.15) & ~terminated
    truncated[3, 2] = terminated[3, 2] = True
    numbers = (terminated.astype(dtype), truncated.astype(dtype))
    for gae in (compute_gae, jax.jit(compute_gae)):  # eagerly and compiled (which round differently)
        as_bools = gae(rewards, values, next_values, terminated, truncated, 0.99, 0.95)
        as_numbers = gae(rewards, values, next_values, *numbers, 0.99, 0.95)
        for a, b in zip(as_numbers, as_bools, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ref_adv, ref_ret = loop_gae(rewards, values, next_values, terminated, truncated, 0.99, 0.95)
    np.testing.assert_allclose(as_numbers[0], ref_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(as_numbers[1], ref_ret, rtol=1e-5, atol=1e-5)
