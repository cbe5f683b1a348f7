"""Shared fixtures: JAX's persistent compilation cache and compiled MJX tasks."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("PJRT_NPROC", "1")
os.environ.setdefault("PPO_JAX_CACHE", str(Path.home() / ".cache" / "ppo_jax" / "xla-tests"))

import jax  # noqa: E402

from ppo_jax.train import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

REPO = Path(__file__).resolve().parent.parent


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
