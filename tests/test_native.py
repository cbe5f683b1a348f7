"""The native backend (MuJoCo's C engine through ``mujoco.batch``) against Gymnasium itself.

Gymnasium's ``v5`` environments are the reference: the same model files with their own
solver settings, stepped by ``mj_step`` one environment at a time in float64. From the
exact MuJoCo state Gymnasium holds before a step (``envs.native.NativePhysics.state_of``)
and the same float32 action, one compiled native step of the whole batch must give what
``gymnasium.make("<Task>-v5").step`` returned, bit for bit at our float32 outputs
(observation, reward, every reward term and scalar ``info`` entry, termination), and the
very same float64 state Gymnasium is left in. Both ways of calling MuJoCo are held to it: the
XLA FFI call (the default) and the Python callback (``PPO_JAX_NATIVE_CALL=callback``).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import types
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import THROUGHPUT, check_failed_step_bootstraps_from_last_obs, tiered

import envs
import ppo_jax
from envs.base import MAXVAL, State
from envs.native import NativeState
from envs.reference import make_native

TASKS = list(envs.GYMNASIUM_IDS)
#: The native backend's two ways of calling MuJoCo (envs.native_ffi.choose); the callback's
#: runs of the per-task tests are in the slow tier.
CALLS = tiered(["ffi", "callback"], default=("ffi",))
SAMPLES = 64
STRIDE = 3
#: Tasks whose samples include terminating steps (the Ant's random actions rarely tip it over).
TERMINATING = ("hopper", "walker2d", "inverted_pendulum", "inverted_double_pendulum", "humanoid")


def _state(task, physics: NativeState, n: int) -> State:
    """A batched native ``State`` at ``physics`` (the other fields are not read by ``step``)."""
    return State(
        physics,
        jnp.zeros((n, task.observation_size)),
        jnp.zeros(n),
        jnp.zeros(n, bool),
        {k: jnp.zeros(n) for k in task.metric_names},
        jnp.zeros((n, 2), jnp.uint32),
        truncated=jnp.zeros(n, bool),
    )


def _gymnasium_steps(name: str, task) -> tuple[list, list, list, list]:
    """Every ``STRIDE``-th step of a seeded random-action Gymnasium rollout (reset at episode
    ends): the native state before it, the action, what ``step`` returned, and the state after."""
    env = make_native(name)
    u = env.unwrapped
    env.reset(seed=0)
    env.action_space.seed(0)
    before, actions, outputs, after = [], [], [], []
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    t = 0
    while len(before) < SAMPLES:
        action = env.action_space.sample()
        start = task.physics.state_of(u.data) if t % STRIDE == 0 else None
        obs, reward, terminated, truncated, info = env.step(action)
        if start is not None:
            row = np.empty(mujoco.mj_stateSize(u.model, spec))
            mujoco.mj_getState(u.model, u.data, row, spec)
            before.append(start)
            actions.append(action)
            outputs.append((obs, reward, terminated, info))
            after.append(row)
        t += 1
        if terminated or truncated:
            env.reset()
    env.close()
    return before, actions, outputs, after


@contextlib.contextmanager
def calling(call: str):
    """Native tasks made inside call MuJoCo by ``call`` (``ffi`` or ``callback``)."""
    old = os.environ.get("PPO_JAX_NATIVE_CALL")
    os.environ["PPO_JAX_NATIVE_CALL"] = call
    try:
        yield
    finally:
        if old is None:
            del os.environ["PPO_JAX_NATIVE_CALL"]
        else:
            os.environ["PPO_JAX_NATIVE_CALL"] = old


def make(name: str, call: str = "ffi") -> envs.Env:
    with calling(call):
        task = envs.make(name, backend="native")
    assert task.physics.call == call, task.physics.call_why
    return task


@pytest.fixture(scope="module")
def native_tasks():
    cache: dict[tuple[str, str], envs.Env] = {}

    def get(name: str, call: str = "ffi") -> envs.Env:
        if (name, call) not in cache:
            cache[name, call] = make(name, call)
        return cache[name, call]

    return get


@pytest.mark.parametrize("call", CALLS)
@pytest.mark.parametrize("name", TASKS)
def test_one_step_equals_gymnasium_bit_for_bit(name, call, native_tasks):
    task = native_tasks(name, call)
    reference = gymnasium.make(envs.gymnasium_id(name)).unwrapped.model.opt
    assert (task.mj_model.opt.solver, task.iterations, task.ls_iterations) == (
        reference.solver,
        reference.iterations,
        reference.ls_iterations,
    ), "the file's own solver settings"
    before, actions, outputs, after = _gymnasium_steps(name, task)
    physics = jax.tree.map(lambda *x: np.stack(x), *before)
    out = jax.device_get(jax.jit(jax.vmap(task.step))(_state(task, physics, SAMPLES), np.stack(actions)))

    np.testing.assert_array_equal(out.obs, np.stack([o[0] for o in outputs]).astype(np.float32))
    np.testing.assert_array_equal(out.reward, np.array([o[1] for o in outputs], np.float32))
    np.testing.assert_array_equal(out.terminated, np.array([o[2] for o in outputs]))
    scalars = sorted(k for k in outputs[0][3] if np.ndim(outputs[0][3][k]) == 0)
    assert set(scalars) <= set(out.metrics), f"info entries not reported: {set(scalars) - set(out.metrics)}"
    for k in scalars:
        ref = np.array([o[3][k] for o in outputs], np.float32)
        np.testing.assert_array_equal(out.metrics[k], ref, err_msg=k)
    rows, _ = NativeState(out.physics.integration, out.physics.before).numbers()
    np.testing.assert_array_equal(rows, np.stack(after), err_msg="the float64 state after the step")
    assert not out.truncated.any() and not out.metrics["physics_resets"].any()
    if name in TERMINATING:
        assert out.terminated.any(), "the samples include terminating steps"


@pytest.mark.parametrize("call", CALLS)
@pytest.mark.parametrize("name", TASKS)
def test_reset_equals_gymnasium(name, call, native_tasks):
    """Our reset at given ``(qpos, qvel)`` is Gymnasium's ``reset`` then ``set_state`` there."""
    task = native_tasks(name, call)
    keys = jax.random.split(jax.random.PRNGKey(1), 8)
    qpos, qvel = jax.device_get(jax.vmap(task.reset_qpos_qvel)(keys))
    ours = jax.device_get(jax.jit(jax.vmap(task.physics.reset))(qpos, qvel, keys))
    env = make_native(name)
    u = env.unwrapped
    for i in range(len(keys)):
        env.reset(seed=i)
        u.set_state(qpos[i].astype(np.float64), qvel[i].astype(np.float64))
        np.testing.assert_array_equal(ours.obs[i], u._get_obs().astype(np.float32))
        for k, v in u._get_reset_info().items():
            if np.ndim(v) == 0:
                assert ours.metrics[k][i] == np.float32(v), k
    env.close()


def test_same_numbers_at_any_thread_count():
    """The callback is a pure function of its inputs: 1 and 3 threads give the same bits."""
    one, three = envs.make("hopper", backend="native", threads=1), envs.make("hopper", backend="native", threads=3)
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (5, 16, 3), minval=-1.0, maxval=1.0)

    def run(task):
        step = jax.jit(jax.vmap(task.step))
        s = jax.jit(jax.vmap(task.reset))(keys)
        for a in actions:
            s = step(s, a)
        return jax.device_get(s)

    jax.tree.map(np.testing.assert_array_equal, run(one), run(three))


@pytest.mark.parametrize("call", CALLS)
def test_an_unstable_simulation_is_contained(call):
    """A blown-up environment ends its episode (truncated) at its last state, is counted, and
    leaves the batch's other environments as they would have been."""
    task = make("hopper", call)
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    s = jax.jit(jax.vmap(task.reset))(keys)
    s = s.replace(physics=jax.device_get(s.physics))
    rows, before = s.physics.numbers()
    bad = rows.copy()
    bad[1, task.physics.qvel_at] = 1e30  # MuJoCo resets such a simulation, with a warning
    bad[2, task.physics.qpos_at.start] = np.nan
    broken = s.replace(physics=NativeState(bad.view(np.uint32), before.view(np.uint32)))
    action = jnp.full((4, 3), 0.5)
    step = jax.jit(jax.vmap(task.step))
    out, ref = jax.device_get(step(broken, action)), jax.device_get(step(s, action))
    np.testing.assert_array_equal(out.truncated, [False, True, True, False])
    np.testing.assert_array_equal(out.metrics["physics_resets"], [0.0, 1.0, 1.0, 0.0])
    assert np.isfinite(out.obs).all() and np.isfinite(out.reward).all()
    np.testing.assert_array_equal(out.physics.integration[1:3], bad[1:3].view(np.uint32), "kept its last state")
    np.testing.assert_array_equal(out.obs[1:3], jax.device_get(s.obs)[1:3], "and its last observation")
    for i in (0, 3):
        np.testing.assert_array_equal(out.obs[i], ref.obs[i])
        np.testing.assert_array_equal(out.physics.integration[i], ref.physics.integration[i])

    # In training, the auto-reset starts a new episode there and the count reaches the metrics.
    env = envs.wrap_for_training(task, 4)
    st = jax.jit(env.reset)(jax.random.PRNGKey(0))
    inner = st.inner.inner.inner
    st = st.replace(inner=st.inner.replace(inner=st.inner.inner.replace(inner=inner.replace(physics=broken.physics))))
    nxt = jax.device_get(jax.jit(env.step)(st, action))
    np.testing.assert_array_equal(nxt.truncated, [False, True, True, False])
    np.testing.assert_array_equal(nxt.completed, [False, True, True, False])
    np.testing.assert_array_equal(nxt.obs[1:3], jax.device_get(st.inner.pool.obs)[1:3], "restarted from the pool")


@pytest.mark.parametrize("call", CALLS)
def test_a_failed_step_bootstraps_from_its_last_observation(call):
    """Through the training wrappers: environments whose physics fails (reset states whose thigh
    spins at 1e6 rad/s: MuJoCo resets them on the first substep, mjWARN_BADQACC; one at time 0,
    one mid-episode, whose clock then jumps back) are counted, truncated, and their ``final_obs``
    is their observation before the step, so GAE bootstraps from V(last valid observation), never V(0)."""
    task = make("hopper", call)
    n = 4
    env = envs.wrap_for_training(task, n)
    st = jax.jit(env.reset)(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    qpos, qvel = (np.array(x) for x in jax.vmap(task.reset_qpos_qvel)(keys))
    qvel[1:3, 3] = 1e6  # within mjMAXVAL, so the reset keeps it (the observation clips it to 10)
    start = jax.device_get(jax.jit(jax.vmap(task.physics.reset))(qpos, qvel, keys))
    rows, before = start.physics.numbers()
    rows = rows.copy()
    rows[2, 0] = 0.5  # mid-episode (time is not observed)
    start = start.replace(physics=NativeState(rows.view(np.uint32), before.view(np.uint32)))
    tl = st.inner.inner
    st = st.replace(inner=st.inner.replace(inner=tl.replace(inner=start)))
    pre_obs = jax.device_get(st.obs)
    np.testing.assert_array_equal(pre_obs, start.obs)
    nxt = jax.device_get(jax.jit(env.step)(st, jnp.full((n, 3), 0.5)))
    failed = [False, True, True, False]
    np.testing.assert_array_equal(nxt.metrics["physics_resets"], np.float32(failed))
    np.testing.assert_array_equal(nxt.truncated, failed)
    np.testing.assert_array_equal(nxt.completed, failed)
    for i in (1, 2):
        check_failed_step_bootstraps_from_last_obs(pre_obs, nxt.final_obs, nxt.reward, nxt.terminated, nxt.truncated, i)
    np.testing.assert_array_equal(nxt.obs[1:3], jax.device_get(st.inner.pool.obs)[1:3], "restarted from the pool")


@pytest.mark.parametrize("call", CALLS)
def test_a_blow_up_on_the_first_substep_from_time_zero_is_caught(call):
    """A reset state (time 0) whose velocity is within mjMAXVAL but whose first substep's ``qacc``
    is not: MuJoCo resets it there, so its clock and numbers look right afterwards and only
    MuJoCo's warning counter shows it. It is counted and rolled back; its neighbours in the
    batch get exactly what they get when stepped without it; the counters do not carry over."""
    task = make("halfcheetah", call)
    phys, n, bad = task.physics, 4, 1
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    qpos, qvel = (np.array(x) for x in jax.vmap(task.reset_qpos_qvel)(keys))
    qvel[bad, 3] = 1e6
    reset, step = jax.jit(jax.vmap(phys.reset)), jax.jit(jax.vmap(task.step))
    s = jax.device_get(reset(qpos, qvel, keys))
    rows, _ = s.physics.numbers()
    assert (rows[:, 0] == 0).all() and np.abs(rows[bad]).max() <= MAXVAL
    action = np.asarray(jax.random.uniform(jax.random.PRNGKey(4), (n, 6), minval=-1.0, maxval=1.0))

    # What MuJoCo itself does with it: a reset on the first substep (mjWARN_BADQACC), after which
    # the clock reads frame_skip substeps and the state is finite: the old checks missed it.
    b = mujoco.batch.Batch(phys.model, nsim=1, nthread=1)
    b.state[:] = rows[bad]
    b.ctrl[:] = action[bad]
    b.step(nstep=task.frame_skip)
    assert b.warning[0, mujoco.mjtWarning.mjWARN_BADQACC, 1] == 1
    np.testing.assert_allclose(b.state[0, 0], task.dt)
    assert np.isfinite(b.state).all() and np.abs(b.state).max() <= MAXVAL

    out = jax.device_get(step(s, action))
    expected = np.arange(n) == bad
    np.testing.assert_array_equal(out.metrics["physics_resets"], expected.astype(np.float32))
    np.testing.assert_array_equal(out.truncated, expected)
    np.testing.assert_array_equal(out.physics.integration[bad], s.physics.integration[bad], "rolled back")
    np.testing.assert_array_equal(out.obs[bad], s.obs[bad], "the observation of the state rolled back to")
    assert out.reward[bad] == 0.0 and not out.terminated[bad]
    assert np.abs(out.obs[bad]).max() == np.float32(1e6), "the pre-step observation, not zero"

    others = ~expected
    alone = jax.device_get(jax.jit(jax.vmap(task.step))(jax.tree.map(lambda x: x[others], s), action[others]))
    for (path, a), b_ in zip(
        jax.tree_util.tree_flatten_with_path(jax.tree.map(lambda x: x[others], out))[0],
        jax.tree.leaves(alone),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b_, err_msg=jax.tree_util.keystr(path))

    # The same pooled Batch (whose simulation `bad` counted a warning) steps a healthy batch:
    # nothing is counted, the old warning does not count again.
    healthy = jax.device_get(jax.jit(jax.vmap(task.reset))(keys))
    again = jax.device_get(step(healthy, action))
    if call == "callback":
        assert len(phys._pool[n]) == 1
    assert not again.truncated.any() and not again.metrics["physics_resets"].any()


@pytest.mark.parametrize("call", CALLS)
def test_humanoid_persistent_batch_steps_exactly_after_its_own_reset(call):
    """The humanoids' persistent batch (one MjData per simulation) resets N environments and then,
    as in training, steps the same N: bit for bit what a fresh task (whose pool has never reset
    N simulations) gives from the same states, and what Gymnasium's ``Humanoid-v5`` gives; and
    after resetting other states it steps mid-episode ones as it did before. (The FFI call's
    batches are pooled per model in the library: its fresh task is the callback's.)"""
    task = make("humanoid", call)
    phys, n, steps = task.physics, 5, 3
    assert phys.rne and "cfrc_ext" in task.fields
    keys = jax.random.split(jax.random.PRNGKey(6), n)
    actions = np.asarray(jax.random.uniform(jax.random.PRNGKey(7), (steps, n, 17), minval=-0.4, maxval=0.4))

    reset, step = jax.jit(jax.vmap(task.reset)), jax.jit(jax.vmap(task.step))  # compiled once, used again below

    def rollout():
        s = reset(keys)
        start = jax.device_get(s)
        out = []
        for a in actions:
            s = step(s, a)
            out.append(jax.device_get(s))
        return start, out

    start, ours = rollout()
    fresh = make("humanoid", "callback")
    assert n not in fresh.physics._pool
    if call == "callback":
        (pooled,) = phys._pool[n]  # the one Batch of n simulations: it did the reset and every step
        assert pooled.persistent and pooled.nsim == n
    s = start
    fresh_step = jax.jit(jax.vmap(fresh.step))
    for t, a in enumerate(actions):
        s = jax.device_get(fresh_step(s, a))
        for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(ours[t])[0], jax.tree.leaves(s), strict=True):
            np.testing.assert_array_equal(x, y, err_msg=f"step {t}: {jax.tree_util.keystr(path)}")
    assert n in fresh.physics._pool and (call == "ffi" or fresh.physics._pool[n][0] is not pooled)

    # As in training, where the auto-reset's refresh resets the pool's states between two steps of
    # the running ones: the pooled batch resets N other states, then steps mid-episode ones.
    jax.block_until_ready(reset(jax.random.split(jax.random.PRNGKey(8), n)))
    again = jax.device_get(step(ours[1], actions[2]))
    assert call == "ffi" or phys._pool[n] == [pooled]
    jax.tree.map(np.testing.assert_array_equal, again, ours[2])

    # Gymnasium's Humanoid-v5 from the same reset states.
    env = make_native("humanoid")
    u = env.unwrapped
    rows, _ = start.physics.numbers()
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    for i in range(n):
        env.reset(seed=i)
        u.set_state(rows[i, phys.qpos_at], rows[i, phys.qvel_at])
        for t, a in enumerate(actions):
            obs, reward, terminated, _, _ = env.step(a[i])
            row = np.empty(mujoco.mj_stateSize(u.model, spec))
            mujoco.mj_getState(u.model, u.data, row, spec)
            got, _ = NativeState(ours[t].physics.integration[i], ours[t].physics.before[i]).numbers()
            np.testing.assert_array_equal(got, row, err_msg=f"env {i} step {t}: state")
            np.testing.assert_array_equal(ours[t].obs[i], obs.astype(np.float32), err_msg=f"env {i} step {t}")
            assert ours[t].reward[i] == np.float32(reward) and ours[t].terminated[i] == terminated
    env.close()
    assert not any(o.metrics["physics_resets"].any() for o in ours)


def test_vmap_over_seeds_steps_all_in_one_call(monkeypatch):
    """``jax.vmap`` over seeds of a batched native env: one host call steps every seed's envs,
    and each seed's numbers are those of stepping it alone (the callback's calls counted)."""
    task = make("halfcheetah", "callback")
    env = envs.wrap_for_eval(task, 3)
    calls: list[int] = []
    host_step = task.physics._host_step

    def counting(integration, before, action):
        calls.append(int(np.prod(action.shape[:-1])))
        return host_step(integration, before, action)

    monkeypatch.setattr(task.physics, "_host_step", counting)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    action = jnp.full((3, 6), 0.3)
    both = jax.device_get(jax.jit(jax.vmap(lambda k: env.step(env.reset(k), action)))(keys))
    assert calls == [6], calls
    one_seed = jax.jit(lambda k: env.step(env.reset(k), action))  # compiled once for both seeds
    for i in range(2):
        alone = jax.device_get(one_seed(keys[i]))
        np.testing.assert_array_equal(both.obs[i], alone.obs)


def _rollout(task: envs.Env, n: int = 4, steps: int = 20) -> list[Any]:
    """Every state of a rollout through the training wrappers from seed 0, with uniform actions
    drawn up to 1.5 times the action box (the task clips nothing; Gymnasium does not either)."""
    env = envs.wrap_for_training(task, n)
    state, step = jax.jit(env.reset)(jax.random.PRNGKey(0)), jax.jit(env.step)
    rng = np.random.default_rng(0)
    out = [jax.device_get(state)]
    for _ in range(steps):
        action = rng.uniform(1.5 * task.action_low, 1.5 * task.action_high, (n, task.action_size))
        state = step(state, jnp.asarray(action, jnp.float32))
        out.append(jax.device_get(state))
    return out


@pytest.mark.parametrize("name", tiered(["ant", "reacher", "humanoid"], default=("ant",)))
def test_the_ffi_call_steps_as_the_callback_does(name):
    """The XLA FFI call and the task's hooks in XLA give the callback's numbers (numpy's, on the
    host) to the bit, in every leaf of the training state: the Ant reads ``cfrc_ext`` from a
    persistent batch, and its 8-dimensional control cost is a float32 sum numpy adds pairwise."""
    ffi, callback = _rollout(make(name, "ffi")), _rollout(make(name, "callback"))
    for t, (a, b) in enumerate(zip(ffi, callback, strict=True)):
        for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(x, y, err_msg=f"step {t}: {jax.tree_util.keystr(path)}")


def test_the_ffi_step_of_a_vmap_over_seeds_is_one_call():
    """``jax.vmap`` over seeds of a batched native env compiles to one FFI call per step."""
    task = make("halfcheetah", "ffi")
    env = envs.wrap_for_eval(task, 3)
    action = jnp.full((3, 6), 0.3)
    hlo = jax.jit(jax.vmap(lambda k: env.step(env.reset(k), action))).lower(jax.random.split(jax.random.PRNGKey(0), 2))
    text = hlo.as_text()
    assert text.count("custom_call @ppo_native_step(") == 1, "one step call for both seeds' envs"
    assert text.count("custom_call @ppo_native_reset(") == 1


def test_a_vmap_over_a_scan_of_ffi_steps_steps_each_run_as_alone():
    """A sweep's runs are a ``jax.vmap`` over the chunk's ``lax.scan``, which batches the traced
    steps outside the FFI step's float64 tracing (Humanoid's hooks take a float64 einsum): each
    run's states are, to the bit, those of its scan alone."""
    task = make("humanoid", "ffi")
    env = envs.wrap_for_eval(task, 2)
    action = jnp.full((2, task.action_size), 0.1)

    def run(key):
        return jax.lax.scan(lambda s, _: (env.step(s, action), None), env.reset(key), None, length=3)[0]

    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    both, alone = jax.device_get(jax.jit(jax.vmap(run))(keys)), jax.jit(run)
    for i in range(2):
        for x, y in zip(jax.tree.leaves(both), jax.tree.leaves(jax.device_get(alone(keys[i]))), strict=True):
            np.testing.assert_array_equal(x[i], y)


@pytest.mark.slow
def test_without_a_compiler_the_native_backend_calls_back_and_says_why(tmp_path, subprocess_env):
    """Where the FFI library cannot be built, the native backend steps through the Python
    callback, and a run's log says so and why."""
    script = (
        "import ppo_jax, envs\n"
        "task = envs.make('hopper', backend='native')\n"
        "print(task.physics.call, '|', task.physics.call_why)\n"
        "cfg = ppo_jax.TrainConfig(env='hopper', backend='native', num_envs=4, unroll_length=8, num_minibatches=1,\n"
        "    update_epochs=1, iterations_per_chunk=1, total_timesteps=32, num_eval_envs=2, output_dir=None,\n"
        "    progress=False)\n"
        "ppo_jax.train(cfg)\n"
    )
    env = {**subprocess_env, "CXX": str(tmp_path / "no-such-c++"), "PPO_JAX_CACHE": str(tmp_path / "cache")}
    env.pop("PPO_JAX_NATIVE_CALL", None)
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    call, why = done.stdout.splitlines()[0].split(" | ")
    assert call == "callback" and "no-such-c++" in why and "cannot run" in why, done.stdout
    assert "native physics: a Python callback (the XLA FFI call is unavailable" in done.stdout, done.stdout[-2000:]


@pytest.mark.slow
def test_a_chunk_of_training_is_the_same_on_both_calls(tmp_path):
    """A run's metrics.csv, every cell but the clock, is the same on the FFI call and the callback."""
    from conftest import NATIVE_TINY

    rows = {}
    for call in ("ffi", "callback"):
        with calling(call):
            cfg = ppo_jax.TrainConfig(**{**NATIVE_TINY, "env": "hopper", "output_dir": str(tmp_path / call)})
            result = ppo_jax.train(cfg)
        rows[call] = {k: v for k, v in result.metrics.items() if not k.endswith("_s")}
    assert rows["ffi"].keys() == rows["callback"].keys()
    for k in rows["ffi"]:
        np.testing.assert_array_equal(rows["ffi"][k], rows["callback"][k], err_msg=k)


@pytest.mark.parametrize("backend", tiered(list(envs.BACKENDS), default=("native",)))
def test_wrapper_semantics_on_both_backends(backend):
    """Time limit, final observation, auto-reset and episode statistics of a real task."""
    task = envs.make("halfcheetah", backend=backend)
    env = envs.wrap_for_training(task, 4, episode_length=3)
    step, s = jax.jit(env.step), jax.jit(env.reset)(jax.random.PRNGKey(0))
    s = jax.jit(env.refresh)(s)
    pool_obs = np.asarray(s.inner.pool.obs)
    rewards = []
    for t in range(3):
        s = step(s, jnp.full((4, 6), 0.5))
        rewards.append(np.asarray(s.inner.reward))
        assert s.truncated.all() == (t == 2) and not s.inner.terminated.any()
    np.testing.assert_allclose(np.asarray(s.completed_return), np.sum(rewards, 0), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(s.completed_length), [3] * 4)
    np.testing.assert_array_equal(np.asarray(s.obs), pool_obs, "the next episode starts from the pool")
    assert not np.allclose(np.asarray(s.final_obs), pool_obs), "the real final observation is kept"
    s = step(s, jnp.full((4, 6), 0.5))
    assert not s.completed.any() and np.asarray(s.episode_length).tolist() == [1] * 4


def test_bad_backend_input_is_refused():
    with pytest.raises(ValueError, match="unknown physics backend 'bullet'"):
        envs.make("hopper", backend="bullet")
    with pytest.raises(ValueError, match="unknown physics backend 'bullet'"):
        ppo_jax.TrainConfig(env="hopper", backend="bullet")
    with pytest.raises(ValueError, match="MJX does not implement PGS"):
        envs.make("humanoid", solver="pgs")
    with pytest.raises(ValueError, match="threads.*native backend"):
        ppo_jax.TrainConfig(env="hopper", backend="mjx", env_kwargs={"threads": 2})
    with pytest.raises(ValueError, match="no option backend"):
        ppo_jax.config.check_task(ppo_jax.TrainConfig(env="hopper", env_kwargs={"backend": "native"}))
    with pytest.raises(ValueError, match="num_devices=2 with backend='native'"):
        ppo_jax.TrainConfig(env="hopper", backend="native", num_devices=2)


def test_native_on_an_accelerator_is_refused(monkeypatch):
    from ppo_jax.core import trainer

    gpu = types.SimpleNamespace(platform="gpu")
    monkeypatch.setattr(trainer.jax, "local_devices", lambda: [gpu])
    with pytest.raises(ValueError, match="use backend='mjx' there"):
        trainer.resolve_devices(ppo_jax.TrainConfig(env="hopper", backend="native"))


NATIVE_SMALL = dict(
    env="hopper",
    backend="native",
    num_envs=16,
    unroll_length=8,
    num_minibatches=2,
    update_epochs=2,
    iterations_per_chunk=2,
    num_eval_envs=4,
    episode_length=50,
    progress=False,
)


@pytest.mark.slow
def test_native_training_compiles_once_and_resumes_bit_for_bit(tmp_path):
    cfg = ppo_jax.TrainConfig(**NATIVE_SMALL, output_dir=str(tmp_path))
    trainer = ppo_jax.make_train(cfg)
    assert len(trainer.devices) == 1 and trainer.devices[0].platform == "cpu"
    traces = []
    step = jax.jit(lambda s: (traces.append(1), trainer.chunk(s))[1], donate_argnums=0)
    state = trainer.place(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    state, _ = step(state)
    state, _ = step(state)
    jax.block_until_ready(state)
    assert len(traces) == 1

    per_chunk = cfg.steps_per_chunk
    straight = ppo_jax.train(cfg.replace(total_timesteps=2 * per_chunk, run_name="straight"))
    ppo_jax.train(cfg.replace(total_timesteps=per_chunk, run_name="split"))
    resumed = ppo_jax.train(
        cfg.replace(total_timesteps=2 * per_chunk, run_name="split", resume=str(tmp_path / "split"))
    )
    assert int(resumed.state.iteration) == int(straight.state.iteration) == 4
    for a, b in zip(
        jax.tree.leaves(jax.device_get(straight.state)), jax.tree.leaves(jax.device_get(resumed.state)), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    assert isinstance(resumed.state.env_state.inner.inner.inner.physics, NativeState)

    # Scored on its backend and in Gymnasium (on MJX: test_a_native_run_scores_on_mjx_as_on_native).
    for backend in ("native", "gymnasium"):
        check_scores(tmp_path / "split", backend)


def check_scores(run_dir, backend: str) -> None:
    report = ppo_jax.evaluate(run_dir, episodes=2, backend=backend)
    assert len(report.returns) == 2 and np.isfinite(report.returns).all(), backend
    assert (report.lengths <= 50).all() and (report.lengths >= 1).all(), backend


#: Scoring one run on both backends with the same seed: the same reset draws and the same
#: deterministic policy, so the Hopper's episodes part only by MJX's float32 physics against the
#: C engine's float64 (its 50-step open-loop returns agree to 1.3e-6, tests/test_fidelity.py).
#: Tolerance on each episode's return, relative to 1 + |return| (measured 2.4e-7, returns near 46);
#: the control, another seed's episodes on the same backend, must each differ by more than 10
#: times it (measured 8.7e-4 to 0.017: the barely trained Hopper falls alike from any start).
SCORE_TOL = 1e-5


@pytest.mark.slow
def test_a_native_run_scores_on_mjx_as_on_native(tmp_path):
    cfg = ppo_jax.TrainConfig(**NATIVE_SMALL, output_dir=str(tmp_path), run_name="r")
    ppo_jax.train(cfg.replace(total_timesteps=cfg.steps_per_chunk))
    run = ppo_jax.load(tmp_path / "r")
    mjx, native = (ppo_jax.evaluate(run, episodes=4, backend=b, seed=3) for b in ("mjx", "native"))
    other = ppo_jax.evaluate(run, episodes=4, backend="native", seed=4)
    gap = np.abs(mjx.returns - native.returns) / (1 + np.abs(native.returns))
    control = np.abs(other.returns - native.returns) / (1 + np.abs(native.returns))
    print(f"returns: native {native.returns}, mjx {mjx.returns}, native seed 4 {other.returns}; gap {gap.max():.2g}")
    np.testing.assert_array_equal(mjx.lengths, native.lengths)
    assert gap.max() <= SCORE_TOL, (mjx.returns, native.returns)
    assert control.min() > 10 * SCORE_TOL, ("the control: another seed scores other episodes", other.returns)


@pytest.mark.slow
def test_native_halfcheetah_learns_to_run():
    """The throughput layout (256 envs x 32 steps, 4 epochs of 8 minibatches, 1.2M env steps:
    about 45 s on 2 cores; the preset's small batches take 8 minutes, and the suite's learning
    checks are the pointmass ones, in seconds). Shorter runs are a lottery: at 400k steps the
    deterministic policy's return swings by hundreds from one chunk to the next (seeds 0, 1, 2
    gave 905 to -341), so one seed proves nothing."""
    cfg = ppo_jax.TrainConfig(env="halfcheetah", backend="native", output_dir=None, progress=False, **THROUGHPUT)
    result = ppo_jax.train(cfg)
    returns = result.evals["return"]
    assert abs(returns[0]) < 50, returns
    assert returns[-1] > 300, returns
    assert np.all(result.metrics["env/physics_resets"][1:] == 0)


@pytest.mark.parametrize("name", tiered(TASKS))
def test_every_task_trains_and_scores_on_native(name, native_tiny_run):
    """A few iterations of every task on the native backend, then scoring it in Gymnasium."""
    result = native_tiny_run(name)
    assert int(result.state.iteration) == 2
    for k, v in result.metrics.items():
        if k.startswith(("train/", "rollout/")):
            assert np.all(np.isfinite(v[1:])), k
    report = ppo_jax.evaluate(result.run_dir, episodes=2, backend="gymnasium")
    assert np.isfinite(report.returns).all() and (report.lengths <= 20).all()
