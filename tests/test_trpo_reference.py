"""TRPO's policy step against sb3-contrib's ``TRPO.train()``, ported to numpy.

The port is independent of ``ppo_jax``: a tanh MLP with a state-independent log-std,
its forward, tangent (Jacobian-vector) and backward passes written out, the Gaussian's
log-probability and per-dimension KL, and sb3-contrib's policy step in float64:

- advantages normalised by their unbiased (``N - 1``) standard deviation (torch's);
- the gradient of the surrogate ``mean(A exp(log pi - log pi_old))``;
- the KL ``KL(pi || pi_old)``, per action dimension (a torch ``Normal``), then ``.mean()``
  over samples *and* dimensions; its Hessian at ``pi_old`` is ``J^T M J / (N A)``
  (``M = diag(1/sigma^2, 2)``), to which the damping is added;
- conjugate gradient as ``sb3_contrib.common.utils.conjugate_gradient_solver`` does it
  (residual tolerance ``1e-10``, the last step returning ``x`` at once), started at zero
  where sb3-contrib starts at ``1e-4`` times Gaussian noise (the one difference, named in
  ``ppo_jax/algos/trpo.py``; :func:`test_sb3s_random_cg_start_changes_the_step_little`
  measures it);
- the step ``sqrt(2 target_kl / s^T H s) s``, then tries shrinking by 0.8, one after
  another, the first with ``kl < target_kl`` and a strictly better surrogate taken, the
  old parameters kept when none is.

``kl_reduction="sum"`` is the same port with the KL summed over the dimensions
(``J^T M J / N``)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppo_jax import TrainConfig
from ppo_jax.algos import trpo
from ppo_jax.algos.base import Context, Samples
from ppo_jax.core.networks import make_networks
from ppo_jax.core.normalize import RunningStats

OBS, HIDDEN, N = 3, (5, 4), 64
WEIGHT_SCALE, LOG_STD_RANGE = 0.2, (-0.3, 0.3)  # conditioned so that float32 CG tracks float64
#: sb3-contrib's ``TRPO`` defaults (``cg_max_steps``, ``cg_damping``,
#: ``line_search_shrinking_factor``, ``line_search_max_iter``, ``target_kl``).
SB3 = dict(cg_max_steps=15, cg_damping=0.1, shrink=0.8, tries=10, target_kl=0.01)


# --------------------------------------------------------------------------- the numpy policy


def forward(layers, x):
    """``mean`` of the tanh MLP and the hidden activations ``[x, h_1, ..., h_L]``."""
    hs = [x]
    for W, b in layers[:-1]:
        hs.append(np.tanh(hs[-1] @ W + b))
    W, b = layers[-1]
    return hs[-1] @ W + b, hs


def tangent(layers, hs, d_layers):
    """``d mean`` along the parameter direction ``d_layers`` (forward-mode, by hand)."""
    dh = np.zeros_like(hs[0])
    for (W, _), (dW, db), h_in, h_out in zip(layers[:-1], d_layers[:-1], hs[:-1], hs[1:], strict=True):
        dh = (1.0 - h_out**2) * (dh @ W + h_in @ dW + db)
    (W, _), (dW, db) = layers[-1], d_layers[-1]
    return dh @ W + hs[-1] @ dW + db


def backward(layers, hs, d_mean):
    """The parameter gradient of ``sum(d_mean * mean)`` (reverse-mode, by hand)."""
    grads = [None] * len(layers)
    g = d_mean
    for k in range(len(layers) - 1, -1, -1):
        W, _ = layers[k]
        grads[k] = (hs[k].T @ g, g.sum(0))
        g = (g @ W.T) * (1.0 - hs[k] ** 2) if k > 0 else None
    return grads


def log_prob(mean, log_std, u):
    z = (u - mean) * np.exp(-log_std)
    return np.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi), -1)


def kl_per_dim(mean_p, log_std_p, mean_q, log_std_q):
    """``KL(p || q)`` of each dimension, ``[N, A]`` (torch's ``Normal``)."""
    var_p, var_q = np.exp(2 * log_std_p), np.exp(2 * log_std_q)
    return log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2 * var_q) - 0.5


class Flat:
    """``(layers, log_std)`` <-> one vector, in this file's own order."""

    def __init__(self, layers, log_std):
        self.shapes = [a.shape for wb in layers for a in wb] + [log_std.shape]

    def ravel(self, layers, log_std):
        return np.concatenate([a.ravel() for wb in layers for a in wb] + [log_std.ravel()])

    def unravel(self, v):
        out, i = [], 0
        for shape in self.shapes:
            size = int(np.prod(shape))
            out.append(v[i : i + size].reshape(shape))
            i += size
        pairs = [(out[k], out[k + 1]) for k in range(0, len(out) - 1, 2)]
        return pairs, out[-1]


# --------------------------------------------------------------------------- sb3-contrib's step, in numpy


def sb3_conjugate_gradient(matvec, b, max_iter, x0, residual_tol=1e-10):
    x = x0.copy()
    residual = b - matvec(x)
    rr = residual @ residual
    if rr < residual_tol:
        return x
    p = residual.copy()
    for i in range(max_iter):
        ap = matvec(p)
        alpha = rr / (p @ ap)
        x = x + alpha * p
        if i == max_iter - 1:
            return x
        residual = residual - alpha * ap
        rr_new = residual @ residual
        if rr_new < residual_tol:
            return x
        p = residual + (rr_new / rr) * p
        rr = rr_new
    return x


def sb3_policy_step(
    layers, log_std, obs, u, old_log_prob, adv, *, kl_reduction, target_kl=SB3["target_kl"], cg_x0=None
):
    """New ``(layers, log_std)``, and ``(accepted, step coefficient, kl)``."""
    damping, shrink, tries, cg_steps = SB3["cg_damping"], SB3["shrink"], SB3["tries"], SB3["cg_max_steps"]
    flat = Flat(layers, log_std)
    theta0 = flat.ravel(layers, log_std)
    n, a = u.shape
    count = n * a if kl_reduction == "mean" else n
    adv = (adv - adv.mean()) / (adv.std(ddof=1) + 1e-8)
    mean0, hs0 = forward(layers, obs)

    def objective_and_kl(theta):
        lay, ls = flat.unravel(theta)
        mean, _ = forward(lay, obs)
        objective = np.mean(adv * np.exp(log_prob(mean, ls, u) - old_log_prob))
        return objective, kl_per_dim(mean, ls, mean0, log_std).sum() / count

    # The surrogate's gradient: d/d mean and d/d log_std of mean(A ratio), then back through the MLP.
    ratio = np.exp(log_prob(mean0, log_std, u) - old_log_prob)
    z2 = (u - mean0) ** 2 * np.exp(-2 * log_std)
    w = (adv * ratio / n)[:, None]
    grad = flat.ravel(backward(layers, hs0, w * (u - mean0) * np.exp(-2 * log_std)), np.sum(w * (z2 - 1.0), 0))

    # The Hessian of the mean KL at theta0 times v, plus the damping.
    precision = np.exp(-2 * log_std)

    def hvp(v):
        d_layers, d_log_std = flat.unravel(v)
        d_mean = tangent(layers, hs0, d_layers)
        back = backward(layers, hs0, precision * d_mean / count)
        return flat.ravel(back, 2.0 * n * d_log_std / count) + damping * v

    x0 = np.zeros_like(theta0) if cg_x0 is None else cg_x0
    direction = sb3_conjugate_gradient(hvp, grad, cg_steps, x0)
    max_step = np.sqrt(2 * target_kl / (direction @ hvp(direction)))
    objective0, _ = objective_and_kl(theta0)
    coef = 1.0
    for _ in range(tries):
        theta = theta0 + coef * max_step * direction
        objective, kl = objective_and_kl(theta)
        # Decisions float32 could take the other way would make the comparison meaningless.
        assert abs(kl - target_kl) > 1e-3 * target_kl, "a try's KL sits on the bound"
        assert kl > target_kl or abs(objective - objective0) > 1e-5, "a try's surrogate ties the old one"
        if kl < target_kl and objective > objective0:
            return flat.unravel(theta), (True, coef, kl)
        coef *= shrink
    return flat.unravel(theta0), (False, 0.0, 0.0)


# --------------------------------------------------------------------------- the comparison


def to_numpy(policy_params):
    p = policy_params["params"]
    dense = [p["MLP_0"][f"Dense_{k}"] for k in range(len(HIDDEN) + 1)]
    f64 = lambda x: np.asarray(x, np.float64)
    return [(f64(d["kernel"]), f64(d["bias"])) for d in dense], f64(p["log_std"])


def problem(action_size: int, kl_reduction: str = "mean", target_kl: float = SB3["target_kl"], seed: int = 0):
    """A context, random policy parameters (not the near-zero initial head) and a batch
    drawn from that policy, with advantages that favour larger first actions."""
    cfg = TrainConfig(
        env="pointmass",
        algo="trpo",
        num_envs=8,
        unroll_length=N // 8,
        num_minibatches=1,
        policy_hidden=HIDDEN,
        normalize_observations=False,
        kl_reduction=kl_reduction,
        target_kl=target_kl,
    )
    assert (cfg.cg_max_steps, cfg.cg_damping, cfg.line_search_shrink, cfg.line_search_steps) == (
        SB3["cg_max_steps"],
        SB3["cg_damping"],
        SB3["shrink"],
        SB3["tries"],
    )  # trpo's defaults are sb3-contrib's
    networks = make_networks(cfg, action_size, -np.ones(action_size), np.ones(action_size))
    ctx = Context(cfg, networks, None, 1)
    rng = np.random.default_rng(seed)
    template = networks.policy.init(jax.random.PRNGKey(0), jnp.zeros((1, OBS)))
    params = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape) * WEIGHT_SCALE, jnp.float32), template)
    params["params"]["log_std"] = jnp.asarray(rng.uniform(*LOG_STD_RANGE, action_size), jnp.float32)
    layers, log_std = to_numpy(params)
    obs = rng.normal(size=(N, OBS)).astype(np.float32)
    mean, _ = forward(layers, obs.astype(np.float64))
    u = (mean + np.exp(log_std) * rng.normal(size=mean.shape)).astype(np.float32)
    old_log_prob = log_prob(mean, log_std, u.astype(np.float64)).astype(np.float32)
    adv = (rng.normal(size=N) + 2.0 * (u[:, 0] - mean[:, 0])).astype(np.float32)
    samples = Samples(
        jnp.asarray(obs), jnp.asarray(u), jnp.asarray(old_log_prob), jnp.zeros(N), jnp.asarray(adv), jnp.asarray(adv)
    )
    data = [x.astype(np.float64) for x in (obs, u, old_log_prob, adv)]
    return ctx, params, samples, (layers, log_std, *data)


def jax_step(ctx, params, samples):
    hp = trpo.TracedParams.from_config(ctx.cfg)
    stats = RunningStats.create(OBS)
    return jax.jit(functools.partial(trpo.policy_step, ctx))(params, samples, stats, hp)


def assert_same_params(got, ref_layers, ref_log_std):
    layers, log_std = to_numpy(got)
    for (W, b), (W_ref, b_ref) in zip(layers, ref_layers, strict=True):
        np.testing.assert_allclose(W, W_ref, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(b, b_ref, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(log_std, ref_log_std, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kl_reduction", ["mean", "sum"])
@pytest.mark.parametrize("action_size", [2, 4])
def test_policy_step_is_sb3_contribs(action_size, kl_reduction):
    ctx, params, samples, (layers, log_std, *data) = problem(action_size, kl_reduction)
    (ref_layers, ref_log_std), (accepted, coef, kl) = sb3_policy_step(layers, log_std, *data, kl_reduction=kl_reduction)
    assert accepted
    new, m = jax_step(ctx, params, samples)
    assert float(m["line_search_accepted"]) == 1.0
    np.testing.assert_allclose(float(m["step_fraction"]), coef, rtol=1e-6)
    np.testing.assert_allclose(float(m["kl"]), kl, rtol=1e-3)
    assert_same_params(new, ref_layers, ref_log_std)
    moved = Flat(layers, log_std)
    step = moved.ravel(ref_layers, ref_log_std) - moved.ravel(layers, log_std)
    assert np.linalg.norm(step) > 1e-2  # the comparison is of a real step


@pytest.mark.parametrize(("kl_reduction", "target_kl", "seed"), [("mean", 3.0, 29), ("sum", 1.0, 3)])
def test_backtracking_is_sb3_contribs(kl_reduction, target_kl, seed):
    """Large bounds, and batches where the full step's KL comes out above the bound: the
    first try is refused and the same later one taken."""
    ctx, params, samples, (layers, log_std, *data) = problem(4, kl_reduction, target_kl=target_kl, seed=seed)
    (ref_layers, ref_log_std), (accepted, coef, kl) = sb3_policy_step(
        layers, log_std, *data, kl_reduction=kl_reduction, target_kl=target_kl
    )
    assert accepted and coef < 1.0, coef
    new, m = jax_step(ctx, params, samples)
    np.testing.assert_allclose(float(m["step_fraction"]), coef, rtol=1e-6)
    np.testing.assert_allclose(float(m["kl"]), kl, rtol=1e-3)
    assert_same_params(new, ref_layers, ref_log_std)


def test_mean_and_sum_take_different_steps():
    """The negative control: with 4 action dimensions, the bound on ``KL_sum / 4`` lets
    the step go further than the bound on ``KL_sum`` (``sqrt(4)`` times without damping;
    about 1.5 times here, where the damping, 4 times heavier against ``F / 4``, takes its
    share), and neither setting's step passes for the other's reference."""
    steps = {}
    for kl_reduction in ("mean", "sum"):
        ctx, params, samples, (layers, log_std, *data) = problem(4, kl_reduction)
        new, _ = jax_step(ctx, params, samples)
        flat = Flat(layers, log_std)
        steps[kl_reduction] = flat.ravel(*to_numpy(new)) - flat.ravel(layers, log_std)
        other = "sum" if kl_reduction == "mean" else "mean"
        (ref_layers, ref_log_std), _ = sb3_policy_step(layers, log_std, *data, kl_reduction=other)
        with pytest.raises(AssertionError):
            assert_same_params(new, ref_layers, ref_log_std)
    ratio = np.linalg.norm(steps["mean"]) / np.linalg.norm(steps["sum"])
    assert 1.2 < ratio < 2.5, ratio


def test_sb3s_random_cg_start_changes_the_step_little():
    """sb3-contrib starts conjugate gradient at ``1e-4 N(0, 1)``, ppo_jax at zero: the
    steps differ by far less than the step."""
    ctx, params, samples, (layers, log_std, *data) = problem(4)
    flat = Flat(layers, log_std)
    theta0 = flat.ravel(layers, log_std)
    zero_start, _ = sb3_policy_step(layers, log_std, *data, kl_reduction="mean")
    x0 = 1e-4 * np.random.default_rng(3).normal(size=theta0.shape)
    noisy_start, _ = sb3_policy_step(layers, log_std, *data, kl_reduction="mean", cg_x0=x0)
    step = flat.ravel(*zero_start) - theta0
    assert np.linalg.norm(flat.ravel(*noisy_start) - flat.ravel(*zero_start)) < 1e-3 * np.linalg.norm(step)
