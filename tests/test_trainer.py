"""The compiled trainer on the pure-JAX PointMass task: compile once, determinism,
resume, traced hyperparameters, early stop, divergence handling, learning; the
algorithm-agnostic parts for each of PPO, A2C and TRPO; behaviour log-probabilities and
the time-limit bootstrap, on probe tasks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import leaves_equal, small, tiered

import envs
import ppo_jax
from ppo_jax import TrainConfig
from ppo_jax.core.normalize import update as update_stats
from ppo_jax.core.trainer import make_train

ALGOS = ("ppo", "a2c", "trpo")


@pytest.fixture(scope="module")
def trainer():
    return make_train(small())


@pytest.mark.parametrize("algo", tiered(list(ALGOS), default=("ppo",)))
def test_chunk_compiles_once(algo):
    trainer = make_train(small(algo))
    traces = []

    def chunk(state):
        traces.append(1)
        return trainer.chunk(state)

    step = jax.jit(chunk, donate_argnums=0)
    state = trainer.place(jax.jit(trainer.init)(jax.random.PRNGKey(0)))  # laid out as the chunk returns it
    state, m1 = step(state)
    state, m2 = step(state)
    jax.block_until_ready(m2)
    assert len(traces) == 1
    assert int(state.iteration) == 2 * trainer.config.iterations_per_chunk
    assert m1["train/param_norm"].shape == (trainer.config.iterations_per_chunk,)


def test_same_seed_same_parameters_and_other_seed_differs(trainer):
    step = jax.jit(trainer.chunk)

    def params(seed):
        state, _ = step(jax.jit(trainer.init)(jax.random.PRNGKey(seed)))
        return jax.device_get(state.params)

    a, b, c = params(0), params(0), params(1)
    assert leaves_equal(a, b)
    assert not leaves_equal(a, c)


def test_hyperparameters_are_traced_not_compiled_in(trainer):
    traces = []

    def chunk(state):
        traces.append(1)
        return trainer.chunk(state)

    step = jax.jit(chunk)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    base, _ = step(state)
    hp = state.hparams.replace(learning_rate=jnp.float32(1e-2), clip_eps=jnp.float32(0.1), gamma=jnp.float32(0.9))
    other, _ = step(state.replace(hparams=hp))
    assert len(traces) == 1
    assert not leaves_equal(base.params, other.params)


@pytest.mark.slow
def test_vmap_over_seeds_matches_separate_runs(trainer):
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    batched, _ = jax.jit(jax.vmap(trainer.chunk))(jax.vmap(trainer.init)(keys))
    for i in range(2):
        single, _ = jax.jit(trainer.chunk)(jax.jit(trainer.init)(keys[i]))
        for x, y in zip(jax.tree.leaves(single.params), jax.tree.leaves(batched.params), strict=True):
            np.testing.assert_allclose(x, y[i], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_target_kl_stops_the_epochs():
    epochs, mbs = 4, 2
    free = make_train(small(update_epochs=epochs, num_minibatches=mbs))
    capped = make_train(small(update_epochs=epochs, num_minibatches=mbs, target_kl=1e-9, learning_rate=1e-2))
    _, m_free = jax.jit(free.chunk)(jax.jit(free.init)(jax.random.PRNGKey(0)))
    _, m_capped = jax.jit(capped.chunk)(jax.jit(capped.init)(jax.random.PRNGKey(0)))
    np.testing.assert_array_equal(m_free["train/minibatch_updates"], epochs * mbs)
    np.testing.assert_array_equal(m_capped["train/minibatch_updates"], mbs)  # one epoch, then stop


@pytest.mark.parametrize("algo", tiered(list(ALGOS), default=("ppo",)))
def test_resume_equals_straight_training(tmp_path, algo):
    chunk_steps = small(algo).steps_per_chunk
    straight = ppo_jax.train(
        small(algo, total_timesteps=2 * chunk_steps, output_dir=str(tmp_path), run_name="straight")
    )
    first = ppo_jax.train(small(algo, total_timesteps=chunk_steps, output_dir=str(tmp_path), run_name="split"))
    assert int(first.state.iteration) == 3
    resumed = ppo_jax.train(
        small(
            algo,
            total_timesteps=2 * chunk_steps,
            output_dir=str(tmp_path),
            run_name="split",
            resume=str(tmp_path / "split"),
        )
    )
    assert int(resumed.state.iteration) == int(straight.state.iteration) == 6
    assert leaves_equal(jax.device_get(straight.state), jax.device_get(resumed.state))
    np.testing.assert_array_equal(resumed.metrics["iteration"], np.arange(0, 7))  # one row per iteration, no gaps
    loaded = ppo_jax.load(tmp_path / "split")
    assert leaves_equal(jax.device_get(loaded.state.params), jax.device_get(resumed.state.params))
    obs = np.zeros((3, 4), np.float32)
    np.testing.assert_allclose(loaded.policy(obs), resumed.policy(obs))


def test_resume_refuses_changed_shapes(tmp_path):
    ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", total_timesteps=1))
    with pytest.raises(ValueError, match=r"num_envs: 16 -> 32"):
        ppo_jax.train(small(output_dir=str(tmp_path), run_name="r", num_envs=32, resume=str(tmp_path / "r")))


def test_divergence_stops_with_message_and_keeps_last_checkpoint(tmp_path):
    good = ppo_jax.train(small(output_dir=str(tmp_path), run_name="d", total_timesteps=1))
    with pytest.raises(ppo_jax.TrainingDiverged, match=r"non-finite .* last good checkpoint \(iteration 3\)"):
        ppo_jax.train(
            small(
                output_dir=str(tmp_path),
                run_name="d",
                total_timesteps=10 * small().steps_per_chunk,
                learning_rate=1e30,
                resume=str(tmp_path / "d"),
            )
        )
    kept = ppo_jax.load(tmp_path / "d")
    assert int(kept.state.iteration) == 3
    assert leaves_equal(jax.device_get(kept.state.params), jax.device_get(good.state.params))


def test_policy_maps_observations_into_the_action_box():
    result = ppo_jax.train(small(total_timesteps=1))
    actions = result.policy(np.random.default_rng(0).normal(size=(10, 4)) * 100)
    assert actions.shape == (10, 2) and np.all(np.abs(actions) <= 1.0)
    assert result.policy(np.zeros(4)).shape == (2,)


@pytest.mark.parametrize(
    "variant",
    [
        {"num_devices": 1},
        pytest.param(
            {"squash": True, "state_dependent_std": True, "clip_value": True, "anneal_lr": True}, marks=pytest.mark.slow
        ),
    ],
    ids=["one-device", "squash-statestd-clipvalue-anneal"],
)
def test_learns_pointmass(variant):
    """A random policy scores ~22 per episode; the preset must reach 75 within its budget
    (on one device, and on every device there is; ``test_sharding`` runs it on two)."""
    check_learns(ppo_jax.preset("pointmass", output_dir=None, progress=False, **variant))


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["a2c", "trpo"])
def test_a2c_and_trpo_learn_pointmass(algo):
    """The same bar for A2C and TRPO, with their presets (200k env steps, on every device there is)."""
    check_learns(ppo_jax.preset("pointmass", algo=algo, output_dir=None, progress=False, eval_every=0))


def check_learns(cfg: TrainConfig) -> None:
    result = ppo_jax.train(cfg)
    returns = result.evals["return"]
    assert returns[0] < 40
    assert returns[-1] >= 75, returns
    assert result.env_steps >= cfg.total_timesteps


def test_learning_rate_anneals_linearly_to_zero():
    cfg = small(anneal_lr=True, learning_rate=1e-3, total_timesteps=2 * small().steps_per_chunk)
    trainer = make_train(cfg)
    step = jax.jit(trainer.chunk)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    lrs = []
    for _ in range(cfg.num_chunks):
        state, m = step(state)
        lrs.extend(np.asarray(m["train/learning_rate"]))
    n = cfg.num_iterations
    np.testing.assert_allclose(lrs, 1e-3 * (1 - np.arange(n) / n), rtol=1e-5)


@pytest.mark.slow
def test_behaviour_log_probs_equal_the_recomputed_ones_before_the_first_update():
    """The log-probabilities the rollout stores are those the update recomputes from the stored
    observations and samples with the same parameters: PPO's ratio is exactly 1 before its first step."""
    from ppo_jax.algos.base import Context
    from ppo_jax.core.rollout import make_rollout

    cfg = small(num_devices=1)
    trainer = make_train(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    stats = update_stats(state.obs_stats, jax.random.normal(jax.random.PRNGKey(1), (64, 4)) * 3.0 + 1.0)
    rollout = make_rollout(trainer.env, trainer.networks, cfg.unroll_length)
    _, tr, _ = jax.jit(rollout)(state.params["policy"], stats, state.env_state, jax.random.PRNGKey(2))
    ctx = Context(cfg, trainer.networks, None, 1)

    def recompute(params, obs, u):
        mean, log_std = ctx.policy(params, stats, obs)
        return trainer.networks.box.log_prob(mean, log_std, u)

    flat = lambda x: x.reshape((cfg.batch_size,) + x.shape[2:])  # noqa: E731
    again = jax.jit(recompute)(state.params["policy"], flat(tr.obs), flat(tr.raw_action))
    np.testing.assert_array_equal(np.asarray(again), np.asarray(flat(tr.log_prob)))

    # Inside the compiled iteration: one epoch of one minibatch measures the ratio before its step.
    one_step = make_train(small(num_devices=1, num_minibatches=1, update_epochs=1))
    _, m = jax.jit(one_step.iteration)(jax.jit(one_step.init)(jax.random.PRNGKey(0)))
    assert float(m["train/ratio"]) == 1.0 and float(m["train/approx_kl"]) == 0.0
    assert float(m["train/clip_fraction"]) == 0.0


class Clock(envs.Env):
    """A probe task whose trajectory does not depend on the actions: observation ``[t, 1]``
    after ``t`` steps, reward 1 per step; terminates at step ``terminate_at`` if given."""

    def __init__(self, terminate_at: int | None = None):
        self.terminate_at = terminate_at

    @property
    def action_size(self) -> int:
        return 1

    def reset(self, key: jax.Array) -> envs.State:
        zero = jnp.zeros((), jnp.float32)
        return envs.State(zero, jnp.array([0.0, 1.0]), zero, jnp.zeros((), bool), {}, key)

    def step(self, state: envs.State, action: jax.Array) -> envs.State:
        t = state.physics + 1.0
        end = jnp.asarray(False) if self.terminate_at is None else t >= self.terminate_at
        return state.replace(physics=t, obs=jnp.stack([t, 1.0]), reward=jnp.float32(1.0), terminated=end)


def gae_loop(rewards, values, next_values, ends, terminal, gamma, lam):
    """GAE of one environment's rollout, step by step."""
    adv, running = np.zeros(len(rewards)), 0.0
    for t in reversed(range(len(rewards))):
        delta = rewards[t] + gamma * (0.0 if terminal[t] else next_values[t]) - values[t]
        running = delta if ends[t] or t == len(rewards) - 1 else delta + gamma * lam * running
        adv[t] = running
    return adv


@pytest.mark.parametrize("how", tiered(["time_limit", "termination"], default=("time_limit",)))
def test_the_trainer_bootstraps_a_time_limit_from_the_final_observation(how):
    """Episodes of 3 steps in an 8-step rollout: at a time limit the value target bootstraps from
    V(final observation [3, 1]), not from V(reset observation [0, 1]); at a termination, from nothing."""
    cfg = TrainConfig(
        env="pointmass", num_envs=4, unroll_length=8, num_minibatches=1, update_epochs=1, normalize_observations=False,
        episode_length=3 if how == "time_limit" else 100, num_devices=1, output_dir=None, progress=False,
    )  # fmt: skip
    trainer = make_train(cfg, task=Clock(terminate_at=None if how == "time_limit" else 3))
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    _, m = jax.jit(trainer.iteration)(state)

    value = lambda t: float(trainer.networks.value.apply(state.params["value"], jnp.array([[t, 1.0]]))[0])  # noqa: E731
    clock = np.arange(8) % 3  # the observation's t before each step
    ends = clock == 2
    values = np.array([value(t) for t in clock])

    def target(bootstrap_at_end: float) -> float:
        nxt = np.where(ends, bootstrap_at_end, [value(t + 1) for t in clock])
        terminal = ends & (how == "termination")
        adv = gae_loop(np.ones(8), values, nxt, ends, terminal, cfg.gamma, cfg.gae_lambda)
        return float(np.mean(adv + values))

    final, reset = target(value(3.0)), target(value(0.0))
    assert abs(value(3.0) - value(0.0)) > 1e-3, "the probe needs the two values to differ"
    assert m["episode/count"] == 4 * 2
    np.testing.assert_allclose(float(m["train/return_target_mean"]), final, rtol=1e-5)
    if how == "time_limit":
        assert abs(final - reset) > 100 * 1e-5 * abs(final)


def test_normalised_rewards_are_clipped_as_vecnormalize_clips_them():
    """``normalize_rewards``: ``clip(r / sqrt(var(G) + 1e-8), -reward_clip, reward_clip)``, SB3's
    ``VecNormalize`` (clip_reward=10), checked against numpy on a return of tiny variance
    with one spike; the config's ``reward_clip`` reaches the compiled program as a traced number."""
    from ppo_jax.core.normalize import RunningStats
    from ppo_jax.core.trainer import scale_rewards

    T, B, gamma = 32, 3, 0.99
    done = np.ones((T, B), bool)  # one-step episodes: each return is its reward
    calm = np.full((T, B), 1e-3, np.float32)
    spiked = calm.copy()
    spiked[20, 1] = 5.0
    out = {}
    for clip in (10.0, np.inf):
        stats, g = RunningStats.create(1), jnp.zeros(B)
        for reward in [calm] * 10 + [spiked]:  # a return of tiny variance, then the spike
            scaled, stats, g = scale_rewards(jnp.asarray(reward), jnp.asarray(done), stats, g, jnp.float32(gamma), clip)
        out[clip] = np.asarray(scaled)
    seen = np.concatenate([calm] * 10 + [spiked]).astype(np.float64)
    raw = spiked / np.sqrt(np.var(seen) + 1e-8)
    assert raw.max() > 10 > np.delete(raw.ravel(), 20 * B + 1).max()  # only the spike is clipped
    np.testing.assert_allclose(out[10.0], np.clip(raw, -10.0, 10.0), rtol=1e-4)
    assert out[10.0].max() == 10.0
    np.testing.assert_allclose(out[np.inf], raw, rtol=1e-4)  # no clip
    hp = make_train(small(normalize_rewards=True, reward_clip=3.0)).init(jax.random.PRNGKey(0)).hparams
    assert float(hp.reward_clip) == 3.0 and float(type(hp).from_config(small()).reward_clip) == 10.0
