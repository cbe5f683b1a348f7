"""Shared fixtures: JAX's persistent compilation cache and compiled MJX tasks; and the configs
and helpers that several test modules share (``from conftest import ...``: test modules do
not import each other)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

# One cache for the whole session, shared by pytest-xdist's two workers (pyproject.toml's addopts)
# and the subprocesses: a program one worker compiled is read by the other. JAX writes an entry
# in place, not atomically; an entry read while the other process still writes it fails to
# decompress, which JAX reports as a warning before compiling the program again.
os.environ.setdefault("PPO_JAX_CACHE", str(Path.home() / ".cache" / "ppo_jax" / "xla-tests"))

import ppo_jax  # noqa: E402, F401  (first: its process-wide XLA settings, see ppo_jax/__init__.py)

# isort: split

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ppo_jax import TrainConfig  # noqa: E402
from ppo_jax.cli import enable_compilation_cache  # noqa: E402
from ppo_jax.core.gae import compute_gae  # noqa: E402
from ppo_jax.tools import gl as _gl  # noqa: E402

enable_compilation_cache()

REPO = Path(__file__).resolve().parent.parent

#: Batch size of the compiled MJX programs of each task. The env contract test
#: and the fidelity tests call the same compiled functions with this leading
#: batch axis, so each task's reset and step compile once per session. The
#: humanoids' batched step costs about 5 ms per environment on a 2-core CPU, and
#: the open-loop fidelity test runs 50 of them, so the humanoids get a smaller batch.
MJX_BATCH: dict[str, int] = {
    "halfcheetah": 128,
    "hopper": 128,
    "walker2d": 128,
    "ant": 64,
    "swimmer": 128,
    "reacher": 128,
    "pusher": 16,  # MJX steps Pusher's model ~100x slower than Hopper's on a CPU (docs/TASKS.md)
    "inverted_pendulum": 128,
    "inverted_double_pendulum": 128,
    "humanoid": 32,
    "humanoidstandup": 32,
}


#: Options of the compiled MJX tasks where they differ from the task's defaults. The Ant's
#: frictional contacts of a free body need elliptic cones for MJX and MuJoCo's C engine to
#: agree: with the file's pyramidal ones, MJX orients each contact's pyramid otherwise (its
#: tangent directions; ``envs.mujoco.MujocoEnv``, ``cone``), and one in six steps from
#: Gymnasium's states differs by up to 1.4 (1 + |x|) on the observation. The fidelity tests
#: compare both engines with the same cone (``envs.reference.make_native(like=...)``).
MJX_OPTIONS: dict[str, dict[str, Any]] = {"ant": {"cone": "elliptic"}}


#: The one MuJoCo task of the default test tier (``pytest``): its MJX programs compile once
#: per session and serve every MJX test there. The other tasks' MJX tests, and the tests
#: that train or spawn processes for minutes, run in the slow tier (``pytest -m slow``).
DEFAULT_TASK = "halfcheetah"


def tiered(names: list[str], default: tuple[str, ...] = (DEFAULT_TASK,)) -> list[Any]:
    """``names`` as ``pytest.mark.parametrize`` values, those not in ``default`` marked slow."""
    return [name if name in default else pytest.param(name, marks=pytest.mark.slow) for name in names]


# How pytest-xdist's two workers share the suite (``--dist loadgroup``, pyproject.toml's addopts).

#: Seconds the long units of work take (``--durations``, two workers, cold cache), for the
#: order below: in the slow tier (where a unit holds a slow test) and in the default tier. Any
#: other unit counts 45 s for one MJX task's tests (mostly compiling), 30 s for one native
#: task's, else 2 s a test.
SLOW_TIER_SECONDS: dict[str, float] = {
    "mjx-humanoidstandup": 190, "mjx-humanoid": 160, "mjx-pusher": 210, "mjx-ant": 280, "mjx-halfcheetah": 60,
    "test_faults.py": 370, "test_halfcheetah_learns_to_run": 225,
    "test_the_parallel_preset_learns_alike_on_mjx_and_native": 225, "test_native.py": 200, "test_suite.py": 25,
    "test_native_halfcheetah_learns_to_run": 100, "test_native_training_compiles_once_and_resumes_bit_for_bit": 70,
    "test_distributed.py": 250, "test_sweep.py": 225, "test_tasks.py": 100, "test_compare.py": 80,
    "test_notebook.py": 75, "test_crash.py": 75, "test_algos.py": 80, "test_trainer.py": 270, "test_cli.py": 70,
}  # fmt: skip
DEFAULT_TIER_SECONDS: dict[str, float] = {
    "mjx-halfcheetah": 60, "test_plot.py": 40, "test_cli.py": 40, "test_bench.py": 30, "test_rundir.py": 30,
    "test_native.py": 30,
}  # fmt: skip
PER_TASK_SECONDS = {"mjx-": 45.0, "native-": 30.0}

#: Tests of a minute or more that share no module fixture: each a unit of its own.
SOLO = (
    "test_halfcheetah_learns_to_run",
    "test_native_halfcheetah_learns_to_run",
    "test_native_training_compiles_once_and_resumes_bit_for_bit",
    "test_the_parallel_preset_learns_alike_on_mjx_and_native",
)


def unit(item: pytest.Item) -> str:
    """The unit of work ``item`` belongs to: the MJX tests of one task (across test_mjx,
    test_fidelity and test_reset_distribution, so that the task's programs compile on one
    worker only, ``compiled_task``), the tests of one task's tiny native run (test_native,
    test_suite, test_video: ``native_tiny_run``), a long test alone (``SOLO``), or else its module (whose
    module fixtures are then built once)."""
    params = getattr(item, "callspec", None)
    params = params.params if params else {}
    if "compiled_task" in item.fixturenames and params.get("backend", "mjx") == "mjx":
        return f"mjx-{params.get('name', DEFAULT_TASK)}"
    if "native_tiny_run" in item.fixturenames:
        return f"native-{params.get('name', DEFAULT_TASK)}"
    name = getattr(item, "originalname", item.name)
    return name if name in SOLO else item.path.name


@pytest.hookimpl(trylast=True)  # after ``-m`` has deselected
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Each test marked with its unit (``xdist_group``), and the units ordered longest first
    (with ``--no-loadscope-reorder`` xdist hands them out in this order), so that no long
    unit starts last while the other worker runs out of work."""
    units = [unit(item) for item in items]
    cost: dict[str, float] = {}
    slow = {name for item, name in zip(items, units, strict=True) if item.get_closest_marker("slow")}
    for name in units:
        cost[name] = cost.get(name, 0.0) + 2.0
    for name in cost:
        guess = next((t for prefix, t in PER_TASK_SECONDS.items() if name.startswith(prefix)), cost[name])
        cost[name] = (SLOW_TIER_SECONDS if name in slow else DEFAULT_TIER_SECONDS).get(name, guess)
    first = {name: i for i, name in reversed(list(enumerate(units)))}
    order = sorted(range(len(items)), key=lambda i: (-cost[units[i]], first[units[i]], i))
    for item, name in zip(items, units, strict=True):
        item.add_marker(pytest.mark.xdist_group(name))
    items[:] = [items[i] for i in order]


@dataclasses.dataclass(frozen=True)
class CompiledTask:
    """One MJX task and its batched, jitted functions (each compiled on first call).

    All take and return states with a leading ``[batch_size]`` axis.

    Attributes:
      step: ``(State, action[B, nu]) -> State``, ``jax.jit(jax.vmap(env.step))``.
      start: ``(keys uint32[B, 2], qpos[B, nq], qvel[B, nv], qacc_warmstart[B, nv],
        given bool[]) -> State``, one compiled program for two uses (:meth:`reset`,
        and :meth:`init` at given states), so that the physics initialisation
        (``mjx.forward``, 10-20 s of compiling per task on 2 cores) compiles once.
      traces: how many times ``start`` and ``step`` were traced (once per
        compilation), for tests that check that the programs are shared.
    """

    name: str
    env: Any
    batch_size: int
    start: Callable[..., Any]
    step: Callable[..., Any]
    traces: dict[str, int]

    def reset(self, keys: jax.Array) -> Any:
        """``jax.vmap(env.reset)(keys)``."""
        zeros = np.zeros((self.batch_size, self.env.mj_model.nv), np.float32)
        qpos = np.zeros((self.batch_size, self.env.mj_model.nq), np.float32)
        return self.start(keys, qpos, zeros, zeros, np.bool_(False))

    def init(self, qpos: np.ndarray, qvel: np.ndarray, qacc_warmstart: np.ndarray) -> Any:
        """``jax.vmap(env.reset_to)(qpos, qvel, qacc_warmstart)``: the states at the given
        physics (e.g. native MuJoCo states), with the reset observation and metrics there."""
        keys = np.zeros((self.batch_size, 2), np.uint32)
        cast = lambda x: np.asarray(x, np.float32)
        return self.start(keys, cast(qpos), cast(qvel), cast(qacc_warmstart), np.bool_(True))


def _compile_task(name: str, **options: Any) -> CompiledTask:
    import envs

    env = envs.make(name, **{**MJX_OPTIONS.get(name, {}), **options})
    traces = {"start": 0, "step": 0}

    def start(key, qpos, qvel, qacc_warmstart, given):
        traces["start"] += 1  # runs only while JAX traces, i.e. once per compilation
        # env.reset(key) is env.reset_to at the task's random (q, v), with these keys.
        key, key_physics = jax.random.split(key)
        q, v = env.reset_qpos_qvel(key_physics)
        pick = lambda x, y: jnp.where(given, x, y)
        return env.reset_to(pick(qpos, q), pick(qvel, v), pick(qacc_warmstart, 0.0), key=key)

    def step(state, action):
        traces["step"] += 1
        return env.step(state, action)

    return CompiledTask(
        name=name,
        env=env,
        batch_size=MJX_BATCH[name],
        start=jax.jit(jax.vmap(start, in_axes=(0, 0, 0, 0, None))),
        step=jax.jit(jax.vmap(step)),
        traces=traces,
    )


@pytest.fixture(scope="session")
def compiled_task() -> Callable[[str], CompiledTask]:
    """``compiled_task(name, **options)``: the task's :class:`CompiledTask` (with ``MJX_OPTIONS``,
    overridden by ``options``), built once per session."""
    cache: dict[tuple, CompiledTask] = {}

    def get(name: str, **options: Any) -> CompiledTask:
        key = (name, *sorted(options.items()))
        if key not in cache:
            cache[key] = _compile_task(name, **options)
        return cache[key]

    return get


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="session")
def subprocess_env() -> dict[str, str]:
    """Environment for CLI subprocesses: same cache, repo importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture(scope="session")
def key() -> jax.Array:
    return jax.random.PRNGKey(0)


# Command-line runs in subprocesses (test_cli, test_crash, test_distributed, test_sweep).

#: The arguments of a tiny pointmass run of ``python -m ppo_jax.train``, whose chunks take milliseconds.
TINY_ARGS = [
    "--env",
    "pointmass",
    "--num-envs",
    "8",
    "--unroll-length",
    "8",
    "--num-minibatches",
    "2",
    "--update-epochs",
    "1",
    "--iterations-per-chunk",
    "2",
    "--num-eval-envs",
    "4",
    "--no-progress",
]


def cli(args, env, timeout=300):
    """``python -m ppo_jax.train *args`` in a subprocess with environment ``env``, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "ppo_jax.train", *args], capture_output=True, text=True, env=env, timeout=timeout
    )


def wait_for(condition, proc: subprocess.Popen, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            raise AssertionError(f"training ended early ({proc.returncode}): {proc.stderr.read()}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("timed out waiting for the training run")
        time.sleep(0.05)


def logged_iterations(run: Path) -> int:
    """Rows in metrics.csv after the header and the starting row."""
    path = run / "metrics.csv"
    return max(0, len(path.read_text().splitlines()) - 2) if path.exists() else 0


# Training configs (``TrainConfig`` keywords).

#: Tiny shapes, no task: those of test_mjx's smoke run, so the compiled chunk is shared through
#: the compilation cache (test_evaluate, test_export, test_video).
TINY_CONFIG = dict(
    num_envs=8,
    unroll_length=8,
    num_minibatches=2,
    update_epochs=2,
    iterations_per_chunk=2,
    total_timesteps=1,
    progress=False,
)

#: A small pointmass run, chunks of 3 iterations (test_trainer, test_sweep, test_export, test_sharding).
SMALL = dict(
    env="pointmass",
    num_envs=16,
    unroll_length=8,
    num_minibatches=2,
    update_epochs=2,
    iterations_per_chunk=3,
    num_eval_envs=8,
    progress=False,
    output_dir=None,
)

#: SMALL for each algorithm (A2C has no minibatches or epochs).
SMALL_BY_ALGO = {
    "ppo": SMALL,
    "a2c": {k: v for k, v in SMALL.items() if k not in ("num_minibatches", "update_epochs")} | {"algo": "a2c"},
    "trpo": SMALL | {"algo": "trpo"},
}


def small(algo: str = "ppo", **kw) -> TrainConfig:
    """SMALL for ``algo`` as a ``TrainConfig``, with ``kw`` on top."""
    return TrainConfig(**{**SMALL_BY_ALGO[algo], **kw})


def leaves_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


#: Two iterations of a few envs on the native backend (test_native, test_video).
NATIVE_TINY = dict(
    backend="native",
    num_envs=8,
    unroll_length=4,
    num_minibatches=2,
    update_epochs=1,
    iterations_per_chunk=2,
    total_timesteps=64,
    num_eval_envs=2,
    episode_length=20,
    progress=False,
)


@pytest.fixture(scope="session")
def native_tiny_run(tmp_path_factory) -> Callable[[str], Any]:
    """``native_tiny_run(name)``: a ``NATIVE_TINY`` run of the task with its run directory,
    trained once per session (test_native, test_suite, test_video)."""
    runs: dict[str, Any] = {}

    def get(name: str) -> Any:
        if name not in runs:
            out = tmp_path_factory.mktemp(f"native-{name}")
            runs[name] = ppo_jax.train(TrainConfig(**{**NATIVE_TINY, "env": name, "output_dir": str(out)}))
        return runs[name]

    return get


#: HalfCheetah's throughput layout (the preset before the sample-efficient ones; docs/RESULTS.md),
#: for the learning tests (test_native, test_mjx).
THROUGHPUT = dict(
    total_timesteps=1_200_000, num_envs=256, unroll_length=32, num_minibatches=8, update_epochs=4, eval_every=0
)


# Failed physics steps, on both backends (test_native, test_mjx).


def gae_with_value_at_zero(obs, final_obs, reward, terminated, truncated, at_zero: float) -> np.ndarray:
    """One step's GAE advantages ``[B]`` (``ppo_jax.core.gae.compute_gae``) under a linear value
    function whose output at the zero observation is ``at_zero``: an arbitrary number, as
    ``V(normalise(0))`` is. Advantages that do not move with ``at_zero`` never evaluated it."""
    w = jnp.linspace(-1.0, 1.0, obs.shape[-1])

    def value(o):
        return jnp.asarray(o) @ w + jnp.where(jnp.all(jnp.asarray(o) == 0, -1), at_zero, 0.0)

    adv, _ = compute_gae(
        *(jnp.asarray(x)[None] for x in (reward, value(obs), value(final_obs), terminated, truncated)), 0.99, 0.95
    )
    return np.asarray(adv[0])


def check_failed_step_bootstraps_from_last_obs(pre_obs, final_obs, reward, terminated, truncated, i: int) -> None:
    """Environment ``i``'s physics failed on this step: its final observation is its observation
    before the step (not zero), and its advantage is ``(gamma - 1) V(pre_obs)``, whatever the
    value function says at the zero observation."""
    pre_obs, final_obs = np.asarray(pre_obs), np.asarray(final_obs)
    assert bool(truncated[i]) and not bool(terminated[i]) and float(reward[i]) == 0.0
    np.testing.assert_array_equal(final_obs[i], pre_obs[i])
    assert np.any(final_obs[i] != 0), "not the zero observation"
    adv = [gae_with_value_at_zero(pre_obs, final_obs, reward, terminated, truncated, z) for z in (0.0, 1e3)]
    np.testing.assert_array_equal(adv[0], adv[1])
    v = float(jnp.asarray(pre_obs[i]) @ jnp.linspace(-1.0, 1.0, pre_obs.shape[-1]))
    np.testing.assert_allclose(adv[0][i], (0.99 - 1.0) * v, rtol=1e-5)
    # The probe does see a zero observation: the old stand-in would have moved the advantage.
    zeroed = final_obs.copy()
    zeroed[i] = 0.0
    old = [gae_with_value_at_zero(pre_obs, zeroed, reward, terminated, truncated, z)[i] for z in (0.0, 1e3)]
    assert old[0] != old[1]


# Rendering (test_video, test_suite).

#: Tests that render with OpenGL: skipped where no library to render with is installed.
needs_gl = pytest.mark.skipif(
    not (
        os.environ.get("MUJOCO_GL")
        or os.environ.get("DISPLAY")
        or _gl._find_library("EGL")
        or _gl._find_library("OSMesa")
    ),
    reason="no OpenGL library to render with (install libegl1 libgl1-mesa-dri, or libosmesa6)",
)
