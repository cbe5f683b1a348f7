"""The algorithms against independent references: the A2C loss and RMSprop step by
hand, PPO's epochs of minibatch steps against a plain loop, conjugate gradient against ``numpy.linalg.solve``, the Fisher-vector product
against the Fisher matrix built in numpy, the trust region of the line search, and
each algorithm's 2-device update against the 1-device one."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from jax.sharding import Mesh, PartitionSpec

from ppo_jax import TrainConfig, losses
from ppo_jax.algos import a2c, ppo, trpo
from ppo_jax.algos.base import Context, Samples
from ppo_jax.core.networks import make_networks
from ppo_jax.core.normalize import RunningStats
from ppo_jax.core.normalize import update as update_stats
from ppo_jax.core.trainer import AXIS

RNG = np.random.default_rng(0)


# --------------------------------------------------------------------------- A2C


def test_a2c_loss_by_hand():
    # Two samples, numbers small enough to do on paper:
    # policy -(2*(-1) + (-1)*(-3))/2 = -0.5; value ((1-0)^2 + (2-4)^2)/2 = 2.5; entropy (1+3)/2 = 2.
    total, m = losses.a2c_loss(
        log_prob=jnp.array([-1.0, -3.0]),
        advantages=jnp.array([2.0, -1.0]),
        values=jnp.array([0.0, 4.0]),
        returns=jnp.array([1.0, 2.0]),
        entropy=jnp.array([1.0, 3.0]),
        vf_coef=0.5,
        ent_coef=0.1,
    )
    np.testing.assert_allclose(float(m["policy_loss"]), -0.5)
    np.testing.assert_allclose(float(m["value_loss"]), 2.5)
    np.testing.assert_allclose(float(m["entropy"]), 2.0)
    np.testing.assert_allclose(float(total), -0.5 + 0.5 * 2.5 - 0.1 * 2.0, rtol=1e-6)


def test_a2c_rmsprop_step_is_pytorchs():
    """Clip to global norm 0.5, then ``v = a v + (1-a) g^2``, ``p -= lr g / (sqrt(v) + eps)``."""
    g = {"a": RNG.normal(size=(3, 2)).astype(np.float32), "b": RNG.normal(size=4).astype(np.float32)}
    p = {"a": np.zeros((3, 2), np.float32), "b": np.zeros(4, np.float32)}
    opt = a2c.optimizer(jnp.float32(0.5), jnp.float32(0.99), 1e-5)
    state = opt.init(p)
    lr, v_np, p_np = 7e-4, {k: np.zeros_like(x) for k, x in p.items()}, {k: x.copy() for k, x in p.items()}
    for _ in range(3):
        upd, state = opt.update(g, state, p)
        p = jax.tree.map(lambda x, u: x - lr * u, p, upd)
        norm = np.sqrt(sum(np.sum(x.astype(np.float64) ** 2) for x in g.values()))
        for k in g:
            gk = g[k] * min(1.0, 0.5 / norm)
            v_np[k] = 0.99 * v_np[k] + 0.01 * gk**2
            p_np[k] = p_np[k] - lr * gk / (np.sqrt(v_np[k]) + 1e-5)
    for k in g:
        np.testing.assert_allclose(np.asarray(p[k]), p_np[k], rtol=1e-5, atol=1e-8)


# --------------------------------------------------------------------------- the Fisher matrix


def linear_policy(d: int, a: int):
    """A linear Gaussian policy ``mean = x W + b``, ``log_std = s``: its Fisher matrix is known."""
    params = {
        "W": RNG.normal(size=(d, a)).astype(np.float32) * 0.5,
        "b": RNG.normal(size=a).astype(np.float32) * 0.1,
        "s": RNG.normal(size=a).astype(np.float32) * 0.3,
    }
    theta, unravel = ravel_pytree(params)

    def distribution(th, x):
        p = unravel(th)
        mean = x @ p["W"] + p["b"]
        return mean, jnp.broadcast_to(p["s"], mean.shape)

    return params, theta, unravel, distribution


def fisher_in_numpy(params, x: np.ndarray, unravel, theta) -> np.ndarray:
    """``mean_i J_i^T diag(1/sigma^2, 2) J_i`` with ``J_i`` written out for the linear policy,
    in the parameter order of ``ravel_pytree`` (found by ravelling unit pytrees)."""
    d, a = params["W"].shape
    n_params = theta.size

    def index(name, *idx):  # position of one parameter in theta
        unit = jax.tree.map(np.zeros_like, params)
        unit[name][idx] = 1.0
        return int(np.argmax(np.asarray(ravel_pytree(unit)[0])))

    W_idx = np.array([[index("W", k, j) for j in range(a)] for k in range(d)])
    b_idx = np.array([index("b", j) for j in range(a)])
    s_idx = np.array([index("s", j) for j in range(a)])
    prec = np.exp(-2.0 * params["s"].astype(np.float64))
    F = np.zeros((n_params, n_params))
    for xi in x.astype(np.float64):
        for j in range(a):  # mean_j depends on W[:, j] (through x) and b[j]; log_std_j on s[j]
            J_mean = np.zeros(n_params)
            J_mean[W_idx[:, j]] = xi
            J_mean[b_idx[j]] = 1.0
            F += prec[j] * np.outer(J_mean, J_mean)
            J_std = np.zeros(n_params)
            J_std[s_idx[j]] = 1.0
            F += 2.0 * np.outer(J_std, J_std)
    return F / len(x)


@pytest.mark.parametrize(("kl_reduction", "divisor"), [("mean", 2), ("sum", 1)])
def test_fisher_vector_product_equals_the_explicit_matrix(kl_reduction, divisor):
    """The summed KL's Fisher matrix; for ``"mean"`` divided by the 2 action dimensions,
    the damping added after."""
    params, theta, unravel, distribution = linear_policy(3, 2)
    x = RNG.normal(size=(50, 3)).astype(np.float32)
    F = fisher_in_numpy(params, x, unravel, theta) / divisor
    fvp = trpo.fisher_vector_product(lambda th: distribution(th, x), theta, jnp.float32(0.1), kl_reduction=kl_reduction)
    for _ in range(3):
        v = RNG.normal(size=theta.size).astype(np.float32)
        np.testing.assert_allclose(np.asarray(fvp(v)), F @ v + 0.1 * v, rtol=1e-4, atol=1e-5)


def test_fisher_is_the_hessian_of_the_kl():
    """The same matrix, differently: the Hessian of ``KL(pi_0 || pi_theta)`` at ``theta_0``."""
    params, theta, unravel, distribution = linear_policy(2, 2)
    x = RNG.normal(size=(20, 2)).astype(np.float32)
    m0, s0 = distribution(theta, x)
    kl = lambda th: jnp.mean(losses.gaussian_kl(m0, s0, *distribution(th, x)))
    H = np.asarray(jax.hessian(kl)(theta))
    np.testing.assert_allclose(H, fisher_in_numpy(params, x, unravel, theta), rtol=1e-4, atol=1e-5)


def test_conjugate_gradient_solves_the_damped_fisher_system():
    params, theta, unravel, distribution = linear_policy(3, 2)
    x = RNG.normal(size=(40, 3)).astype(np.float32)
    A = fisher_in_numpy(params, x, unravel, theta) + 0.1 * np.eye(theta.size)
    b = RNG.normal(size=theta.size)
    expected = np.linalg.solve(A, b)
    matvec = lambda v: jnp.asarray(A, jnp.float32) @ v
    for steps in (theta.size, 3 * theta.size):  # exact after n steps; later steps are masked out
        solution, residual = trpo.conjugate_gradient(matvec, jnp.asarray(b, jnp.float32), steps)
        np.testing.assert_allclose(np.asarray(solution), expected, rtol=2e-3, atol=2e-3)
        assert np.all(np.isfinite(np.asarray(solution))) and float(residual) < 1e-4
    few, _ = trpo.conjugate_gradient(matvec, jnp.asarray(b, jnp.float32), 2)
    assert np.linalg.norm(np.asarray(few) - expected) > 1e-2  # two steps are not the solution


def test_conjugate_gradient_of_zero_is_zero():
    solution, _ = trpo.conjugate_gradient(lambda v: 2.0 * v, jnp.zeros(5), 15)
    np.testing.assert_array_equal(np.asarray(solution), 0.0)


# --------------------------------------------------------------------------- the TRPO step


def trpo_context(**kw) -> Context:
    cfg = TrainConfig(env="pointmass", algo="trpo", num_envs=8, unroll_length=16, num_minibatches=2, **kw)
    networks = make_networks(cfg, 2, -np.ones(2), np.ones(2))
    return Context(cfg, networks, None, 1)


def fake_samples(ctx: Context, n: int, key):
    """Samples drawn from a freshly initialised policy, with random advantages."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    obs = jax.random.normal(k1, (n, 4)) * 2.0
    params = {
        "policy": ctx.networks.policy.init(k2, obs[:1]),
        "value": ctx.networks.value.init(k3, obs[:1]),
    }
    stats = update_stats(RunningStats.create(4), obs)
    mean, log_std = ctx.policy(params["policy"], stats, obs)
    u = mean + jnp.exp(log_std) * jax.random.normal(k4, mean.shape)
    adv = jax.random.normal(jax.random.fold_in(key, 7), (n,)) + (u[:, 0] - mean[:, 0])  # favours larger u_0
    samples = Samples(obs, u, ctx.networks.box.log_prob(mean, log_std, u), jnp.zeros(n), adv, adv)
    return params, stats, samples


def numpy_kl(m0, s0, m1, s1) -> float:
    m0, s0, m1, s1 = (np.asarray(v, np.float64) for v in (m0, s0, m1, s1))
    return float(np.mean(np.sum(s1 - s0 + (np.exp(2 * s0) + (m0 - m1) ** 2) / (2 * np.exp(2 * s1)) - 0.5, -1)))


@pytest.mark.parametrize(
    ("target_kl", "kl_reduction"), [(0.01, "mean"), pytest.param(0.001, "mean", marks=pytest.mark.slow), (0.01, "sum")]
)
def test_accepted_trpo_step_stays_in_the_trust_region_and_improves(target_kl, kl_reduction):
    ctx = trpo_context(target_kl=target_kl, kl_reduction=kl_reduction)
    params, stats, samples = fake_samples(ctx, 256, jax.random.PRNGKey(1))
    hp = trpo.TracedParams.from_config(ctx.cfg)
    new_policy, m = jax.jit(functools.partial(trpo.policy_step, ctx))(params["policy"], samples, stats, hp)
    assert float(m["line_search_accepted"]) == 1.0
    m0, s0 = ctx.policy(params["policy"], stats, samples.obs)
    m1, s1 = ctx.policy(new_policy, stats, samples.obs)
    # KL(new || old) (sb3-contrib's order), for "mean" divided by the 2 action dimensions.
    kl = numpy_kl(m1, s1, m0, s0) / (2 if kl_reduction == "mean" else 1)
    assert 0 < kl < target_kl
    np.testing.assert_allclose(kl, float(m["kl"]), rtol=1e-3)
    # The surrogate mean(A_norm * ratio), recomputed in numpy, went up.
    adv = np.asarray(samples.advantage, np.float64)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    logp = lambda mu, ls: np.asarray(ctx.networks.box.log_prob(mu, ls, samples.raw_action), np.float64)
    before = np.mean(adv * np.exp(logp(m0, s0) - np.asarray(samples.log_prob)))
    after = np.mean(adv * np.exp(logp(m1, s1) - np.asarray(samples.log_prob)))
    assert after > before
    np.testing.assert_allclose(after - before, float(m["surrogate_gain"]), rtol=1e-2, atol=1e-6)


@pytest.mark.slow
def test_rejected_step_leaves_the_policy_unchanged():
    ctx = trpo_context()
    params, stats, samples = fake_samples(ctx, 128, jax.random.PRNGKey(2))
    theta, unravel = ravel_pytree(params["policy"])
    objective = lambda th: jnp.mean(samples.advantage * jnp.sum(ctx.policy(unravel(th), stats, samples.obs)[0], -1))
    grad = jax.grad(objective)(theta)
    kl = lambda th: jnp.float32(0.0)
    # Every try walks downhill: none improves the objective, so none is taken.
    new, m = trpo.line_search(objective, kl, theta, -grad, objective(theta), 0.01, 0.8, 10)
    assert float(m["line_search_accepted"]) == 0.0 and float(m["step_fraction"]) == 0.0
    np.testing.assert_array_equal(np.asarray(new), np.asarray(theta))
    # Uphill, but every try is outside a tiny trust region: rejected as well.
    kl = lambda th: jnp.sum(jnp.square(th - theta))
    new, m = trpo.line_search(objective, kl, theta, 10 * grad, objective(theta), 1e-12, 0.8, 10)
    assert float(m["line_search_accepted"]) == 0.0
    np.testing.assert_array_equal(np.asarray(new), np.asarray(theta))
    # And the whole step with no advantage signal moves nothing.
    flat = samples.replace(advantage=jnp.zeros_like(samples.advantage))
    hp = trpo.TracedParams.from_config(ctx.cfg)
    unchanged, m = trpo.policy_step(ctx, params["policy"], flat, stats, hp)
    assert float(m["line_search_accepted"]) == 0.0
    for a, b in zip(jax.tree.leaves(unchanged), jax.tree.leaves(params["policy"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# --------------------------------------------------------------------------- PPO


@pytest.mark.slow
@pytest.mark.parametrize("target_kl", [None, 1e9])
def test_ppo_update_equals_a_loop_over_minibatches_normalised_one_by_one(target_kl):
    """Two epochs of four minibatches against a plain loop: each epoch's permutation (the
    epoch's key, as the learner splits it), each minibatch's advantages normalised over that
    minibatch in numpy, ``losses.ppo_loss``'s gradient, clipping and Adam, one step at a time.
    Without a KL bound the step is taken directly; with one that never binds, inside the
    branch that early stopping needs: both are that loop."""
    cfg = TrainConfig(
        env="pointmass", num_envs=8, unroll_length=8, num_minibatches=4, update_epochs=2, target_kl=target_kl
    )
    networks = make_networks(cfg, 2, -np.ones(2), np.ones(2))
    ctx = Context(cfg, networks, None, 1)
    params, stats, samples = fake_samples(ctx, 64, jax.random.PRNGKey(5))
    hp = ppo.TracedParams.from_config(cfg)
    learner = ppo.make_learner(ctx)
    key = jax.random.PRNGKey(1)
    got, _, metrics = jax.jit(lambda p, o: learner.update(p, o, samples, stats, hp, hp.learning_rate, key))(
        params, learner.init(params)
    )
    assert float(metrics["minibatch_updates"]) == 8

    def loss(p, mb, adv):
        mean, log_std = ctx.policy(p["policy"], stats, mb.obs)
        return losses.ppo_loss(
            networks.box.log_prob(mean, log_std, mb.raw_action),
            mb.log_prob,
            adv,
            ctx.value(p["value"], stats, mb.obs),
            mb.value,
            mb.ret,
            networks.box.entropy(log_std),
            cfg.clip_eps,
            cfg.vf_coef,
            cfg.ent_coef,
        )[0]

    opt = ppo.optimizer(jnp.float32(cfg.max_grad_norm), cfg.adam_eps)
    ref, state = params, opt.init(params)
    for epoch_key in jax.random.split(key, cfg.update_epochs):
        perm = np.asarray(jax.random.permutation(epoch_key, 64))
        for rows in perm.reshape(4, 16):
            mb = jax.tree.map(lambda x: x[rows], samples)
            a = np.asarray(mb.advantage, np.float64)
            adv = jnp.asarray((a - a.mean()) / (a.std() + 1e-8), jnp.float32)
            grads = jax.grad(loss)(ref, mb, adv)
            updates, state = opt.update(grads, state, ref)
            ref = jax.tree.map(lambda p, u: p - cfg.learning_rate * u, ref, updates)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    assert any(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(params), strict=True))


# --------------------------------------------------------------------------- devices


@pytest.mark.skipif(jax.local_device_count() < 2, reason="needs two host devices")
@pytest.mark.parametrize("algo", [pytest.param("ppo", marks=pytest.mark.slow), "a2c", "trpo"])
def test_update_on_two_devices_equals_one_device(algo):
    """Each device holds half the samples; the averaged update is the whole batch's: the same
    parameters and the same metrics, gradient norms included (Adam and RMSprop are nearly
    scale-invariant, so a gradient off by a factor of the device count shows in the norms)."""
    sizes = dict(num_minibatches=1, update_epochs=2) if algo == "ppo" else {}  # one minibatch: no shuffle
    cfg = TrainConfig(env="pointmass", algo=algo, num_envs=8, unroll_length=16, **sizes)
    networks = make_networks(cfg, 2, -np.ones(2), np.ones(2))
    one = Context(cfg, networks, None, 1)
    two = Context(cfg, networks, AXIS, 2)
    params, stats, samples = fake_samples(one, 128, jax.random.PRNGKey(3))
    module = {"ppo": ppo, "a2c": a2c, "trpo": trpo}[algo]
    hp = module.TracedParams.from_config(cfg)
    if algo in ("ppo", "a2c"):
        opt_state = module.make_learner(one).init(params)
        key = jax.random.PRNGKey(0)

        def fn(ctx):
            def update(s):
                new, _, m = module.make_learner(ctx).update(params, opt_state, s, stats, hp, hp.learning_rate, key)
                return new, m

            return update
    else:  # the policy step (the value function's minibatches are shuffled per device)
        fn = lambda ctx: (
            lambda s: ({"policy": (out := module.policy_step(ctx, params["policy"], s, stats, hp))[0]}, out[1])
        )
    expected, expected_metrics = jax.jit(fn(one))(samples)
    mesh = Mesh(np.array(jax.local_devices()[:2]), (AXIS,))
    split = jax.tree.map(lambda _: PartitionSpec(AXIS), samples)
    got, got_metrics = jax.jit(
        jax.shard_map(fn(two), mesh=mesh, in_specs=(split,), out_specs=PartitionSpec(), check_vma=False)
    )(samples)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-6)
    assert set(got_metrics) == set(expected_metrics)
    norms = [k for k in expected_metrics if k.endswith("grad_norm")]
    assert norms, expected_metrics
    for k in expected_metrics:
        np.testing.assert_allclose(float(got_metrics[k]), float(expected_metrics[k]), rtol=2e-4, atol=1e-6, err_msg=k)
    # ...and the update did something.
    before = jax.tree.leaves({k: params[k] for k in expected})
    assert any(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(expected), before, strict=True))
