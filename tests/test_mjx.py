"""MJX tasks: the env contract for every registered MuJoCo task, and a training smoke run."""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DEFAULT_TASK, THROUGHPUT, check_failed_step_bootstraps_from_last_obs, tiered

import envs
import ppo_jax
from envs.mujoco import mjx

MJX_TASKS = list(envs.GYMNASIUM_IDS)


@pytest.mark.parametrize("name", tiered(MJX_TASKS))
def test_env_contract(name, compiled_task):
    """Sizes, dtypes, metrics, finiteness and reset noise, with the session's compiled
    batched reset and step (the same programs the fidelity tests use)."""
    task = compiled_task(name)
    env, n = task.env, task.batch_size
    reference = gymnasium.make(envs.gymnasium_id(name))
    assert (env.observation_size,) == reference.observation_space.shape  # Gymnasium v5's sizes and bounds
    assert (env.action_size,) == reference.action_space.shape == env.action_low.shape == env.action_high.shape
    np.testing.assert_array_equal(env.action_low, reference.action_space.low)
    np.testing.assert_array_equal(env.action_high, reference.action_space.high)
    reference.close()

    key = jax.random.PRNGKey(0)
    s0 = task.reset(jax.random.split(key, n))
    action = jax.random.uniform(key, (n, env.action_size), minval=env.action_low, maxval=env.action_high)
    s1 = task.step(s0, action)
    s2 = task.step(s1, action)
    assert s0.obs.shape == (n, env.observation_size) and s0.obs.dtype == jnp.float32
    assert set(s0.metrics) == set(s1.metrics) and s1.metrics, "reset and step report the same metrics"
    for s in (s0, s1, s2):
        assert np.all(np.isfinite(s.obs)) and np.all(np.isfinite(s.reward))
        assert s.reward.shape == (n,) and s.terminated.shape == (n,) and s.terminated.dtype == jnp.bool_
    assert not np.allclose(s0.obs, s2.obs), "stepping changes the observation"
    assert not np.allclose(s0.obs[0], s0.obs[1]), "reset noise differs between environments"


@pytest.mark.parametrize("name", tiered(["halfcheetah", "hopper"], default=()))
def test_reset_without_forward_steps_as_with_it(name, compiled_task):
    """Tasks that skip ``mjx.forward`` at reset: the reset state's observation and metrics,
    and the whole state after one step, equal bit for bit those from the reset with the forward pass."""
    task = compiled_task(name)
    env, n = task.env, task.batch_size
    assert not env.reset_forward
    s0 = task.reset(jax.random.split(jax.random.PRNGKey(3), n))
    assert not np.any(s0.physics.xpos), "the reset skipped the forward pass"
    forward = jax.jit(jax.vmap(lambda d: mjx.forward(env.mjx_model, d).replace(qpos=d.qpos)))
    ref0 = s0.replace(physics=forward(s0.physics))
    assert np.any(ref0.physics.xpos) and np.any(ref0.physics.qfrc_bias)
    np.testing.assert_array_equal(jax.vmap(lambda d: env.observe(d, jnp))(ref0.physics), s0.obs)
    metrics = dict(s0.metrics)
    np.testing.assert_array_equal(metrics.pop("physics_resets"), 0.0)  # the backend's count, not the task's
    reset_metrics = jax.vmap(lambda d: env.reset_metrics(d, jnp))(ref0.physics)
    jax.tree.map(np.testing.assert_array_equal, reset_metrics, metrics)

    action = jax.random.uniform(jax.random.PRNGKey(4), (n, env.action_size), minval=-1.0, maxval=1.0)
    s1, ref1 = task.step(s0, action), task.step(ref0, action)  # the same compiled step
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(s1)[0], jax.tree.leaves(ref1), strict=True):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))


def test_a_failed_step_is_undone_truncated_and_counted(compiled_task):
    """An environment whose step leaves the physics non-finite (or beyond mjMAXVAL) gets back
    its state before the step and that state's observation (so that the truncation bootstraps
    GAE from V(last valid observation), not V(0): the observation is what the auto-reset keeps
    as ``final_obs``), zero reward, ``truncated`` and a count in ``physics_resets``; the
    batch's other environments step as they would have."""
    task = compiled_task(DEFAULT_TASK)
    env, n = task.env, task.batch_size
    s0 = task.reset(jax.random.split(jax.random.PRNGKey(5), n))
    s0 = jax.device_get(s0)
    qpos, qvel = np.array(s0.physics.qpos), np.array(s0.physics.qvel)
    qvel[1, 0] = 1e30
    qpos[2, 1] = np.nan
    broken = s0.replace(physics=s0.physics.replace(qpos=qpos, qvel=qvel))
    action = np.full((n, env.action_size), 0.5, np.float32)
    out, ref = jax.device_get(task.step(broken, action)), jax.device_get(task.step(s0, action))
    expected = np.zeros(n, bool)
    expected[1:3] = True
    np.testing.assert_array_equal(out.truncated, expected)
    np.testing.assert_array_equal(out.metrics["physics_resets"], expected.astype(np.float32))
    assert not ref.truncated.any() and not ref.metrics["physics_resets"].any()
    assert np.isfinite(out.obs).all() and np.isfinite(out.reward).all()
    np.testing.assert_array_equal(out.obs[1:3], s0.obs[1:3], "the observation before the step")
    assert not out.terminated[1:3].any()
    for i in (1, 2):
        check_failed_step_bootstraps_from_last_obs(s0.obs, out.obs, out.reward, out.terminated, out.truncated, i)
    np.testing.assert_array_equal(out.physics.qvel[1:3], qvel[1:3], "kept its state before the step")
    keep = ~expected
    np.testing.assert_array_equal(out.obs[keep], ref.obs[keep])
    np.testing.assert_array_equal(out.physics.qpos[keep], ref.physics.qpos[keep])


@pytest.mark.slow
def test_halfcheetah_trains_a_few_iterations_with_finite_metrics():
    cfg = ppo_jax.TrainConfig(
        env="halfcheetah",
        backend="mjx",
        num_envs=8,
        unroll_length=8,
        num_minibatches=2,
        update_epochs=2,
        iterations_per_chunk=2,
        total_timesteps=256,
        num_eval_envs=2,
        episode_length=20,
        output_dir=None,
        progress=False,
    )
    result = ppo_jax.train(cfg)
    assert int(result.state.iteration) == 4
    for k, v in result.metrics.items():
        if k.startswith(("train/", "env/", "rollout/")):
            assert np.all(np.isfinite(v[1:])), k
    assert np.all(np.isfinite(result.evals["return"])) and len(result.evals["return"]) == 2
    assert result.metrics["episode/count"][1:].sum() == 8  # 32 steps per env: one 20-step episode each


@pytest.mark.slow
def test_halfcheetah_learns_to_run():
    """The throughput layout's first 400k steps on MJX (about 3 minutes): the cheetah must run forward."""
    cfg = ppo_jax.TrainConfig(
        env="halfcheetah", backend="mjx", output_dir=None, progress=False, **{**THROUGHPUT, "total_timesteps": 400_000}
    )
    result = ppo_jax.train(cfg)
    returns = result.evals["return"]
    assert abs(returns[0]) < 50  # the initial mean action barely moves it
    assert returns[-1] > 300, returns
