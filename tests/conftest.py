"""Shared fixtures: JAX's persistent compilation cache and compiled MJX tasks."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("PPO_JAX_CACHE", str(Path.home() / ".cache" / "ppo_jax" / "xla-tests"))

import ppo_jax  # noqa: E402, F401  (first: its process-wide XLA settings, see ppo_jax/__init__.py)

# isort: split

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ppo_jax.train import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

REPO = Path(__file__).resolve().parent.parent

#: Batch size of the compiled MJX programs of each task. The env contract test
#: and the fidelity tests call the same compiled functions with this leading
#: batch axis, so each task's reset and step compile once per session. The
#: humanoids' batched step costs about 5 ms per environment on a 2-core CPU, and
#: the open-loop fidelity test runs 50 of them, so the humanoids get a smaller batch.
MJX_BATCH: dict[str, int] = {"halfcheetah": 128, "hopper": 128, "reacher": 128, "humanoid": 32, "humanoidstandup": 32}


#: The one MuJoCo task of the default test tier (``pytest``): its MJX programs compile once
#: per session and serve every MJX test there. The other tasks' MJX tests, and the tests
#: that train or spawn processes for minutes, run in the slow tier (``pytest -m slow``).
DEFAULT_TASK = "halfcheetah"


def tiered(names: list[str], default: tuple[str, ...] = (DEFAULT_TASK,)) -> list[Any]:
    """``names`` as ``pytest.mark.parametrize`` values, those not in ``default`` marked slow."""
    return [name if name in default else pytest.param(name, marks=pytest.mark.slow) for name in names]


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


def _compile_task(name: str) -> CompiledTask:
    import envs

    env = envs.make(name)
    traces = {"start": 0, "step": 0}

    def start(key, qpos, qvel, qacc_warmstart, given):
        traces["start"] += 1  # runs only while JAX traces, i.e. once per compilation
        # env.reset(key) is env.reset_to at the task's random (q, v), with these keys.
        key, key_physics = jax.random.split(key)
        q, v = env._reset_qpos_qvel(key_physics)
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
    """``compiled_task(name)``: the task's :class:`CompiledTask`, built once per session."""
    cache: dict[str, CompiledTask] = {}

    def get(name: str) -> CompiledTask:
        if name not in cache:
            cache[name] = _compile_task(name)
        return cache[name]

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
