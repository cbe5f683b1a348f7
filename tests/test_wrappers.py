"""Wrapper semantics on a tiny inline env whose observation is its own step counter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.base import Env, State

LIMIT = 5


class Counter(Env):
    """obs = [steps since reset, step at which it terminates]; reward = the action."""

    episode_length = LIMIT

    @property
    def action_size(self) -> int:
        return 1

    def reset(self, key):
        term_at = jax.random.randint(key, (), 2, 9).astype(jnp.float32)  # > LIMIT: truncation comes first
        obs = jnp.stack([jnp.float32(0.0), term_at])
        return State(obs, obs, jnp.float32(0.0), jnp.bool_(False), {"reward_action": jnp.float32(0.0)}, key)

    def step(self, state, action):
        obs = state.obs.at[0].add(1.0)
        return state.replace(
            physics=obs, obs=obs, reward=action[0], terminated=obs[0] >= obs[1], metrics={"reward_action": action[0]}
        )


UNROLL = 4  # steps between two ``refresh`` calls, as in a rollout


@pytest.fixture(scope="module")
def trajectory():
    num_envs, steps = 16, 40
    env = envs.wrap_for_training(Counter(), num_envs)
    actions = jax.random.uniform(jax.random.PRNGKey(3), (steps, num_envs, 1))

    def body(s, a):
        s2 = env.step(s, a)
        return s2, (
            s.obs,
            s2.obs,
            s2.final_obs,
            s2.reward,
            s2.terminated,
            s2.truncated,
            s2.completed,
            s2.completed_return,
            s2.completed_length,
            s2.metrics["reward_action"],
        )

    def unroll(s, a):
        return jax.lax.scan(body, env.refresh(s), a)

    def run(k):
        _, out = jax.lax.scan(unroll, env.reset(k), actions.reshape((-1, UNROLL) + actions.shape[1:]))
        return jax.tree.map(lambda x: x.reshape((steps,) + x.shape[2:]), out)

    out = jax.jit(run)(jax.random.PRNGKey(0))
    return [np.asarray(x) for x in out] + [np.asarray(actions)[..., 0]]


def test_final_observation_is_kept_and_next_episode_starts_fresh(trajectory):
    prev, obs, final, *_ = trajectory
    np.testing.assert_array_equal(final[..., 0], prev[..., 0] + 1)  # the step really happened
    done = trajectory[4] | trajectory[5]
    np.testing.assert_array_equal(obs[..., 0][done], 0.0)  # reset observation after an ending
    np.testing.assert_array_equal(obs[~done], final[~done])  # otherwise obs is the step's obs
    assert done.sum() > 20


def test_truncation_and_termination_flags(trajectory):
    _, _, final, _, terminated, truncated, *_ = trajectory
    np.testing.assert_array_equal(terminated, final[..., 0] >= final[..., 1])
    np.testing.assert_array_equal(truncated, final[..., 0] >= LIMIT)
    assert truncated.any() and terminated.any() and (truncated & ~terminated).any()
    assert final[..., 0].max() == LIMIT  # no episode outlives the limit


def test_resets_draw_new_initial_states(trajectory):
    obs, done = trajectory[1], trajectory[4] | trajectory[5]
    assert len(np.unique(obs[..., 1][done])) > 3
    # The same environment starts later episodes from new draws (refreshed between unrolls).
    redrawn = [len(np.unique(obs[:, b, 1][done[:, b]])) > 1 for b in range(obs.shape[1])]
    assert sum(redrawn) > obs.shape[1] // 2


def test_refresh_redraws_exactly_the_used_reset_states():
    env = envs.wrap_for_training(Counter(), 64)
    step, refresh = jax.jit(env.step), jax.jit(env.refresh)  # each compiled once (a new jax.jit traces again)
    s = jax.jit(env.reset)(jax.random.PRNGKey(1))
    for _ in range(2):  # episodes that terminate after 2 steps end here; the limit is 5
        s = step(s, jnp.zeros((64, 1)))
    ended, before = np.asarray(s.completed), s.inner.pool
    np.testing.assert_array_equal(np.asarray(s.inner.used), ended)
    assert 0 < ended.sum() < 64
    # Each ended episode restarted from its pool entry.
    np.testing.assert_array_equal(np.asarray(s.obs)[ended], np.asarray(before.obs)[ended])
    after = refresh(s).inner
    assert not np.asarray(after.used).any()
    new_phys, old_phys = np.asarray(after.pool.inner.physics), np.asarray(before.inner.physics)
    np.testing.assert_array_equal(new_phys[~ended], old_phys[~ended])  # untouched where unused
    old_ids, new_ids = (np.asarray(p.inner.key) for p in (before, after.pool))
    assert (new_ids[ended] != old_ids[ended]).any(axis=-1).all()  # a new draw where used
    np.testing.assert_array_equal(new_ids[~ended], old_ids[~ended])
    np.testing.assert_array_equal(np.asarray(after.pool.steps), 0)
    # With nothing used, a refresh changes no reset state.
    again = refresh(refresh(s)).inner.pool
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(after.pool), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_episode_statistics(trajectory):
    _, _, final, reward, terminated, truncated, completed, ret, length, metric, actions = trajectory
    np.testing.assert_allclose(reward, actions)
    np.testing.assert_allclose(metric, actions)
    done = terminated | truncated
    np.testing.assert_array_equal(completed, done)
    for b in range(reward.shape[1]):
        running = 0.0
        for t in range(reward.shape[0]):
            running += reward[t, b]
            if done[t, b]:
                assert ret[t, b] == pytest.approx(running, rel=1e-5)
                assert length[t, b] == final[t, b, 0]
                running = 0.0
            else:
                assert ret[t, b] == 0.0 and length[t, b] == 0


def test_eval_wrapper_truncates_without_reset():
    env = envs.wrap_for_eval(Counter(), 3, episode_length=2)
    s = env.reset(jax.random.PRNGKey(0))
    s = env.step(s, jnp.zeros((3, 1)))
    assert not s.truncated.any()
    s = env.step(s, jnp.zeros((3, 1)))
    assert s.truncated.all()
    np.testing.assert_array_equal(s.obs[:, 0], 2.0)


def test_registry_errors_list_what_exists():
    with pytest.raises(ValueError, match="unknown task 'no-such-task'. The tasks are .*halfcheetah.*pointmass"):
        envs.make("no-such-task")
    with pytest.raises(ValueError, match="has no option bogus; its options are: dt"):
        envs.make("pointmass", bogus=1)
    assert {"halfcheetah", "hopper", "reacher", "humanoid", "humanoidstandup", "pointmass"} <= set(envs.names())


def test_batch_in_groups_equals_one_vmap():
    """More than ``max_vmap`` envs run as a ``lax.map`` over groups; nothing else changes."""
    task = envs.make("pointmass")
    whole, grouped = envs.wrappers.Batch(task, 12), envs.wrappers.Batch(task, 12, max_vmap=5)
    assert (whole.group_size, grouped.group_size) == (12, 4)
    key = jax.random.PRNGKey(3)
    s_whole, s_grouped = jax.jit(whole.reset)(key), jax.jit(grouped.reset)(key)
    action = jax.random.uniform(key, (12, task.action_size), minval=-1.0, maxval=1.0)
    s_whole, s_grouped = jax.jit(whole.step)(s_whole, action), jax.jit(grouped.step)(s_grouped, action)
    for a, b in zip(jax.tree.leaves(s_whole), jax.tree.leaves(s_grouped), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
