"""Tasks by name or Gymnasium id, and a user's own task (``examples/puck.py``, outside the package):
found by its path, checked for the mistakes a definition can make, trained on both backends."""

from __future__ import annotations

import csv
import json
import sys
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REPO, cli

import envs
import ppo_jax
from envs.hopper import Hopper
from envs.mujoco import MujocoEnv

#: The example task, by the path a user gives on the command line.
PUCK = str(REPO / "examples" / "puck.py") + ":Puck"
#: A few iterations of tiny shapes (``ppo_jax.train``).
FEW = dict(
    num_envs=8,
    unroll_length=8,
    num_minibatches=2,
    update_epochs=1,
    iterations_per_chunk=2,
    total_timesteps=128,
    num_eval_envs=4,
    progress=False,
)


@pytest.mark.parametrize("name", sorted(envs.GYMNASIUM_IDS))
def test_gymnasium_ids_name_our_tasks(name):
    gym_id = envs.GYMNASIUM_IDS[name]
    spec = gymnasium.spec(gym_id)  # a real Gymnasium registration, of the MuJoCo suite
    assert spec.entry_point.startswith("gymnasium.envs.mujoco.") and spec.version == 5
    for spelling in (gym_id, gym_id.lower(), gym_id.upper(), name):
        assert envs.canonical(spelling) == name
    assert ppo_jax.TrainConfig(env=gym_id).env == name  # the run's config names the task one way
    assert ppo_jax.preset(gym_id) == ppo_jax.preset(name)
    assert envs.get_class(gym_id) is envs.get_class(name)


def test_every_gymnasium_mujoco_task_is_here():
    """Gymnasium's v5 MuJoCo suite, as Gymnasium registers it, is our list of tasks."""
    theirs = {
        i for i, s in gymnasium.registry.items() if s.version == 5 and "gymnasium.envs.mujoco" in str(s.entry_point)
    }
    assert theirs == set(envs.GYMNASIUM_IDS.values()) and len(theirs) == 11


@pytest.mark.parametrize(
    "given,says",
    [
        ("Walker2d-v4", "Gymnasium's Walker2d-v5"),
        ("walkr2d", "did you mean 'walker2d' or 'Walker2d-v5'"),
        ("InvertedPendulm-v5", "'InvertedPendulum-v5'"),
        ("CartPole-v1", "The tasks are ant, halfcheetah"),
    ],
)
def test_unknown_names_name_the_closest(given, says):
    with pytest.raises(ValueError, match="unknown task") as err:
        envs.canonical(given)
    assert says in str(err.value)
    with pytest.raises(ValueError, match=f"env={given!r}: unknown task"):
        ppo_jax.TrainConfig(env=given)


def test_cli_refuses_an_unknown_id(subprocess_env):
    out = cli(["--env", "Swimer-v5", "--no-progress"], subprocess_env, timeout=120)
    assert out.returncode == 2, out.stderr
    assert "did you mean 'Swimmer-v5'" in out.stderr and "Traceback" not in out.stderr


# ---- a task of one's own


class _Reads(Hopper):
    """Hopper whose observation also reads body positions, which it does not list in ``fields``."""

    def observe(self, d: Any, xp: Any) -> Any:
        return xp.concatenate([super().observe(d, xp), d.xpos[..., 1, :]], axis=-1)


class _Declares(Hopper):
    observation_size = 12  # Hopper's is 11


class _Matrix(Hopper):
    def observe(self, d: Any, xp: Any) -> Any:
        return xp.stack([d.qpos, d.qvel], axis=-2)  # [2, 6]: not one flat vector


class _Typo(Hopper):
    fields = ("xpso",)


class _Metrics(Hopper):
    def reset_metrics(self, d: Any, xp: Any) -> dict[str, Any]:
        return {"x_position": d.qpos[..., 0]}


class _Jnp(Hopper):
    """Hopper's observation computed with ``jnp`` instead of the ``xp`` it is given: on the native
    backend it would run in JAX, in float32, inside the host callback."""

    def observe(self, d: Any, xp: Any) -> Any:
        return jnp.concatenate([d.qpos[..., 1:], jnp.clip(d.qvel, -10.0, 10.0)], axis=-1)


class _OldObservation(Hopper):
    """A Hopper whose observation is written under the former name: without the check the backends
    would call Hopper's ``observe`` and ignore it."""

    def _get_obs(self, d: Any, xp: Any = jnp) -> Any:
        return d.qpos


class _OldNames(MujocoEnv):
    """The example task written to the former, private hook names."""

    def __init__(self, **physics: Any) -> None:
        super().__init__(str(REPO / "examples" / "puck.xml"), 5, **physics)

    def _reset_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        return jnp.zeros(self.mj_model.nq, jnp.float32), jnp.zeros(self.mj_model.nv, jnp.float32)

    def _get_obs(self, d: Any, xp: Any = jnp) -> Any:
        return xp.concatenate([d.qpos, d.qvel], axis=-1)

    def _reset_metrics(self, d: Any, xp: Any = jnp) -> dict[str, Any]:
        return {}

    def _transition(self, before: Any, after: Any, action: Any, xp: Any = jnp) -> tuple[Any, Any, dict[str, Any]]:
        return xp.zeros(after.qpos.shape[:-1]), xp.zeros(after.qpos.shape[:-1], bool), {}


@pytest.fixture
def make_class():
    """``envs.make`` of a task class, registered under a name free in the registry and taken out of it
    after the test (the registry is process-wide: a name left there would change what later tests see)."""
    registered = []

    def make(cls: type, backend: str) -> envs.Env:
        name = f"test-tasks-{cls.__name__.strip('_').lower()}-{backend}"
        assert name not in envs.names()
        envs.register(name, cls)
        registered.append(name)
        return envs.make(name, backend=backend)

    yield make
    for name in registered:
        envs._REGISTRY.pop(name, None)  # envs has no public unregister


@pytest.mark.parametrize("backend", envs.BACKENDS)
@pytest.mark.parametrize(
    "cls,says",
    [
        (_Reads, "reads the physics field 'xpos', which it does not list: add it to the task's `fields`"),
        (_Declares, "declares observation_size = 12, but observe returns 11 numbers"),
        (_Matrix, "must return one flat vector per environment .* returned shape \\(2, 6\\)"),
        (_Metrics, "reset_metrics reports \\['x_position'\\] but transition"),
        (_Jnp, "_Jnp.observe computes with jax.numpy when given xp=numpy: write it with the xp it is given"),
    ],
)
def test_a_definition_that_cannot_work_is_refused_when_made(cls, says, backend, make_class):
    """On both backends alike (MJX's data has every field, so without the check a task reading an
    unlisted one would run on MJX and fail on native), by ``envs.make``, before anything is traced."""
    with pytest.raises(ValueError, match=says):
        make_class(cls, backend)
    with pytest.raises(ValueError, match=says):
        cls(backend=backend).check_definition()  # the same check, called directly


@pytest.mark.parametrize("backend", envs.BACKENDS)
def test_hooks_under_their_former_names_are_refused_naming_the_new_ones(backend, make_class):
    """A class written to the former, private hook names is refused by ``envs.make`` with each old
    name and the new one; a subclass of a task that overrides one under its old name too (without
    the check it would be built, its override silently ignored)."""
    with pytest.raises(ValueError) as err:
        make_class(_OldNames, backend)
    for old, new in [
        ("_reset_qpos_qvel", "reset_qpos_qvel(self, key)"),
        ("_get_obs", "observe(self, d, xp)"),
        ("_reset_metrics", "reset_metrics(self, d, xp)"),
        ("_transition", "transition(self, before, after, action, xp)"),
    ]:
        assert f"_OldNames defines {old}: the hook is now {new}; rename it" in str(err.value)
    with pytest.raises(ValueError, match=r"^_OldObservation defines _get_obs: the hook is now observe\(self, d, xp\)"):
        make_class(_OldObservation, backend)


def test_a_field_that_is_not_mujocos_is_refused():
    with pytest.raises(ValueError, match="_Typo.fields lists 'xpso', which is not an array field of mujoco.MjData"):
        _Typo(backend="native")


def test_a_task_path_that_does_not_resolve_says_what_to_give(tmp_path):
    """The name of a path is only checked for its form; finding the class says what is wrong."""
    missing = str(tmp_path / "nothing.py") + ":Task"
    assert envs.canonical(missing) == missing
    with pytest.raises(ValueError, match="there is no file"):
        envs.get_class(missing)
    with pytest.raises(ValueError, match="cannot import 'no_such_module'.*PYTHONPATH"):
        envs.get_class("no_such_module:Task")
    with pytest.raises(ValueError, match="has no task class 'Cart'.*its task classes: Puck"):
        envs.get_class(PUCK.replace(":Puck", ":Cart"))
    with pytest.raises(ValueError, match="not a task name or a path to a task class"):
        envs.canonical("tasks.py:not-a-class")
    with pytest.raises(ValueError, match="env=.*there is no file"):
        ppo_jax.config.check_task(ppo_jax.TrainConfig(env=missing))  # imports the task to check it


@pytest.fixture
def puck_by_name():
    """A task name free in the registry, and taken out of it again after the test: the registry
    is process-wide, and a name left there would change what later tests see (envs.names())."""
    assert "puck-by-name" not in envs.names()
    yield "puck-by-name"
    envs._REGISTRY.pop("puck-by-name", None)  # envs has no public unregister


def test_the_example_is_found_by_its_path_and_registered_by_name(puck_by_name):
    assert envs.canonical(PUCK) == PUCK
    cls = envs.get_class(PUCK)
    assert PUCK in envs.names()  # registered under its path once imported
    assert cls.__name__ == "Puck" and "examples" in sys.modules[cls.__module__].__file__
    envs.register(puck_by_name, cls)
    assert envs.make(puck_by_name, backend="native").observation_size == 6
    with pytest.raises(ValueError, match="already registered"):
        envs.register(puck_by_name, Hopper)


def rollout(task: envs.Env, keys: jax.Array, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observations, rewards and terminations of ``actions[T, B]`` from resets at ``keys[B]``."""
    state = jax.jit(jax.vmap(task.reset))(keys)
    step = jax.jit(jax.vmap(task.step))
    obs, rewards, done = [np.asarray(state.obs)], [], []
    for a in actions:
        state = step(state, a)
        obs.append(np.asarray(state.obs))
        rewards.append(np.asarray(state.reward))
        done.append(np.asarray(state.terminated))
    return np.stack(obs), np.stack(rewards), np.stack(done)


@pytest.mark.slow
def test_the_example_trains_on_both_backends_and_they_agree(tmp_path, subprocess_env):
    """A few iterations on each backend from the command line (the task found by its path, in a
    new process, and again by ``evaluate``); then one rollout: MuJoCo's C engine in float64 and
    MJX in float32 step the same resets and actions to the same numbers."""
    runs = {}
    for backend in envs.BACKENDS:
        args = ["--env", PUCK, "--backend", backend, "--output-dir", str(tmp_path), "--run-name", backend]
        args += ["--num-devices", "1"] if backend == "mjx" else []  # one random stream, as on native
        for k, v in FEW.items():
            if k != "progress":
                args += [f"--{k.replace('_', '-')}", str(v)]
        out = cli([*args, "--no-progress"], subprocess_env)
        assert out.returncode == 0, out.stderr
        runs[backend] = json.loads((tmp_path / backend / "config.json").read_text())
        assert runs[backend]["env"] == PUCK and runs[backend]["backend"] == backend
        rows = (tmp_path / backend / "metrics.csv").read_text().splitlines()
        assert len(rows) == 2 + FEW["total_timesteps"] // (FEW["num_envs"] * FEW["unroll_length"])
    # Each run's first iteration, from the same seed: the same resets and policy, so the same rewards.
    first = {}
    for b in runs:
        with open(tmp_path / b / "metrics.csv") as f:
            first[b] = list(csv.DictReader(f))[1]  # row 0 is the evaluation before training
    assert first["mjx"]["iteration"] == first["native"]["iteration"] == "1"
    np.testing.assert_allclose(
        float(first["mjx"]["rollout/reward"]), float(first["native"]["rollout/reward"]), atol=1e-4
    )
    # The runs were made by another process: their config.json is data, and the task is imported on trust.
    scores = {b: ppo_jax.evaluate(tmp_path / b, episodes=4, backend=b, seed=3, trust_task=True) for b in envs.BACKENDS}
    np.testing.assert_allclose(scores["mjx"].returns, scores["native"].returns, rtol=1e-4)

    keys = jax.random.split(jax.random.PRNGKey(7), 16)
    actions = np.random.default_rng(0).uniform(-1, 1, (60, 16, 2)).astype(np.float32)
    actions[:, :4, 0] = 1.0  # four pucks pushed off the table's +x edge
    (obs_m, rew_m, done_m), (obs_n, rew_n, done_n) = (
        rollout(envs.make(PUCK, backend=b), keys, actions) for b in ("mjx", "native")
    )
    np.testing.assert_allclose(obs_m, obs_n, atol=2e-5)
    np.testing.assert_allclose(rew_m, rew_n, atol=2e-5)
    np.testing.assert_array_equal(done_m, done_n)
    assert done_n[:, :4].any(0).all() and not done_n[:, 4:].any(), "the pushed pucks left the table, the others not"
