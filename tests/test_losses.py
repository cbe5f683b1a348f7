"""PPO's loss against values computed by hand, and which terms the clip turns off."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppo_jax.core import losses
from ppo_jax.core.networks import ActionBox, gaussian_entropy, gaussian_log_prob, squash_log_det

EPS = 0.2
# Four samples, one per case of the clip: ratio above/below the range, advantage +/-.
RATIO = np.array([1.5, 1.5, 0.5, 1.1], np.float32)
ADV = np.array([2.0, -1.0, 1.0, -3.0], np.float32)
OLD = np.log(np.array([0.3, 0.2, 0.4, 0.1], np.float32))
NEW = OLD + np.log(RATIO)


def test_clipped_surrogate_by_hand():
    # min(rho*A, clip(rho)*A) per sample:
    #   1.5*2=3.0 vs 1.2*2=2.4 -> 2.4 (clipped)
    #   1.5*-1=-1.5 vs 1.2*-1=-1.2 -> -1.5 (unclipped)
    #   0.5*1=0.5 vs 0.8*1=0.8 -> 0.5 (unclipped)
    #   1.1*-3=-3.3 vs 1.1*-3 -> -3.3 (inside the range)
    expected = -(2.4 - 1.5 + 0.5 - 3.3) / 4
    loss, m = losses.clipped_surrogate(NEW, OLD, ADV, EPS)
    assert float(loss) == pytest.approx(expected, rel=1e-5)
    assert float(m["clip_fraction"]) == pytest.approx(0.25)
    kl = np.mean((RATIO - 1) - np.log(RATIO))
    assert float(m["approx_kl"]) == pytest.approx(kl, rel=1e-5)


def test_clip_turns_off_exactly_the_gradient_it_should():
    grad = jax.grad(lambda lp: losses.clipped_surrogate(lp, OLD, ADV, EPS)[0])(jnp.asarray(NEW))
    # d/d logp of -(rho*A)/N is -rho*A/N where unclipped; zero where the clip is active.
    expected = np.array([0.0, -1.5 * -1.0, -0.5 * 1.0, -1.1 * -3.0]) / 4
    np.testing.assert_allclose(grad, expected, rtol=1e-5, atol=1e-7)


def test_value_loss_plain_and_clipped_by_hand():
    v = np.array([1.0, 3.0], np.float32)
    old = np.array([0.0, 2.9], np.float32)
    ret = np.array([2.0, 0.0], np.float32)
    assert float(losses.value_loss(v, ret)) == pytest.approx(0.5 * (1.0 + 9.0) / 2)
    # sample 0: clipped value 0.2 -> (0.2-2)^2 = 3.24 > (1-2)^2 = 1; sample 1: clipped 3.0 -> same 9.
    assert float(losses.value_loss(v, ret, old, 0.2)) == pytest.approx(0.5 * (3.24 + 9.0) / 2, rel=1e-5)


def test_ppo_loss_combines_terms_with_signs_and_weights():
    v = np.array([0.5, 1.0, -1.0, 2.0], np.float32)
    ret = np.array([1.0, 1.0, 0.0, 0.0], np.float32)
    ent = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    total, m = losses.ppo_loss(NEW, OLD, ADV, v, v, ret, ent, EPS, vf_coef=0.5, ent_coef=0.01)
    pg = -(2.4 - 1.5 + 0.5 - 3.3) / 4
    vf = 0.5 * (0.25 + 0 + 1 + 4) / 4
    assert float(total) == pytest.approx(pg + 0.5 * vf - 0.01 * 2.5, rel=1e-5)
    assert float(m["entropy"]) == pytest.approx(2.5)
    assert float(m["value_loss"]) == pytest.approx(vf, rel=1e-5)


def test_normalize_advantages():
    a = np.array([1.0, 2.0, 3.0, 10.0], np.float32)
    z = np.asarray(losses.normalize_advantages(a))
    np.testing.assert_allclose(z, (a - a.mean()) / a.std(), rtol=1e-5)
    rows = np.random.default_rng(0).normal(2.0, 3.0, (4, 16)).astype(np.float32)  # e.g. 4 minibatches
    z = np.asarray(losses.normalize_advantages(rows))
    ref = (rows - rows.mean(1, keepdims=True)) / rows.std(1, keepdims=True)
    np.testing.assert_allclose(z, ref, rtol=1e-5, atol=1e-6)


def test_gaussian_density_entropy_and_tanh_jacobian_against_numpy():
    rng = np.random.default_rng(0)
    mean, log_std, u = (rng.normal(size=(5, 3)).astype(np.float32) for _ in range(3))
    std = np.exp(log_std)
    ref = np.sum(-0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * math.log(2 * math.pi), -1)
    np.testing.assert_allclose(gaussian_log_prob(mean, log_std, u), ref, rtol=1e-5)
    np.testing.assert_allclose(
        gaussian_entropy(log_std), np.sum(0.5 * np.log(2 * math.pi * math.e * std**2), -1), rtol=1e-5
    )
    np.testing.assert_allclose(squash_log_det(u), np.sum(np.log(1 - np.tanh(u) ** 2), -1), rtol=1e-4, atol=1e-5)
    box = ActionBox.create(np.full(3, -2.0), np.full(3, 4.0), squash=True)
    np.testing.assert_allclose(box.to_env(u), -2.0 + (np.tanh(u) + 1) * 3.0, rtol=1e-5)
    clip_box = ActionBox.create(np.full(3, -0.4), np.full(3, 0.4), squash=False)
    np.testing.assert_allclose(clip_box.to_env(u), np.clip(u, -0.4, 0.4))
