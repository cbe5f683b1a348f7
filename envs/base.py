"""The functional, unbatched task contract.

A task is an object with two pure functions::

    reset(key)           -> State      # key: a raw PRNG key, uint32[2]
    step(state, action)  -> State      # action: float32[action_size]

Both work on a single environment; batching, time limits, auto-reset and
episode statistics come from :mod:`envs.wrappers`. Sizes are read with
``jax.eval_shape`` so asking for them never runs the simulator.
"""

from __future__ import annotations

import abc
import functools
import os
import types
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

#: MuJoCo's ``mjMAXVAL``: larger positions or velocities make ``mj_step`` reset the data;
#: both physics backends treat a step that reaches them as a failed one
#: (docs/ARCHITECTURE.md#when-a-physics-step-fails), and the observation statistics leave out
#: rows with larger entries (:func:`ppo_jax.core.normalize.update`). Defined here, where
#: importing it costs neither MuJoCo nor MJX.
MAXVAL = 1e10


def usable_cores() -> int:
    """The cores this process may use (its CPU affinity where the system has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@struct.dataclass
class State:
    """What a task returns from ``reset`` and ``step`` (one environment).

    Attributes:
      physics: the task's simulator state (an ``mjx.Data`` for MuJoCo tasks,
        any pytree for pure-JAX tasks).
      obs: observation after the step, ``float32[obs_size]``.
      reward: reward of the step, ``float32[]``.
      terminated: the episode reached a terminal state (no bootstrap), ``bool[]``.
      metrics: the reward terms and diagnostics of the step, each ``float32[]``,
        keyed by the names Gymnasium uses in its ``info`` dict.
      key: the task's own PRNG key, for tasks with stochastic dynamics.
      truncated: the episode must end without being terminal (bootstrap from
        ``obs``), ``bool[]``, e.g. where a physics step failed
        (docs/ARCHITECTURE.md#when-a-physics-step-fails); ``None`` for tasks that never do
        this. :class:`envs.wrappers.TimeLimit` adds its own time limit to it.
    """

    physics: Any
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    metrics: Mapping[str, jax.Array]
    key: jax.Array
    truncated: jax.Array | None = None


class Env(abc.ABC):
    """Base class of every task. Subclasses implement ``reset`` and ``step``.

    Actions live in the box ``[action_low, action_high]``; a task may receive
    actions outside it (Gymnasium does not clip either), and the trainer clips
    its samples into the box before stepping.
    """

    #: Steps after which Gymnasium's registration truncates an episode.
    episode_length: int = 1000

    @abc.abstractmethod
    def reset(self, key: jax.Array) -> State:
        """Starts an episode from the PRNG ``key``."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """Advances one environment step (``frame_skip`` physics steps)."""

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        """Number of action dimensions."""

    @property
    def action_low(self) -> np.ndarray:
        """Lower bound of each action dimension (``float32[action_size]``)."""
        return -np.ones(self.action_size, np.float32)

    @property
    def action_high(self) -> np.ndarray:
        """Upper bound of each action dimension (``float32[action_size]``)."""
        return np.ones(self.action_size, np.float32)

    @functools.cached_property
    def observation_size(self) -> int:
        """Number of observation dimensions, from ``jax.eval_shape`` of reset."""
        state = jax.eval_shape(self.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
        return int(state.obs.shape[-1])

    @property
    def metric_names(self) -> tuple[str, ...]:
        """Names of the per-step metrics (reward terms) this task reports."""
        state = jax.eval_shape(self.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
        return tuple(sorted(state.metrics))

    @property
    def unwrapped(self) -> Env:
        return self

    def check_definition(self) -> None:
        """Raises ``ValueError``, saying what to change, where the task's definition cannot work
        (``envs.make`` calls it on every task it builds). Here: the action box, ``action_size``
        numbers on each side, low <= high; a MuJoCo task checks its hooks too
        (:meth:`envs.mujoco.MujocoEnv.check_definition`)."""
        low, high = np.asarray(self.action_low), np.asarray(self.action_high)
        size = int(self.action_size)
        if low.shape != (size,) or high.shape != (size,) or not np.all(low <= high):
            raise ValueError(
                f"{type(self).__name__}: action_low and action_high must be {size} numbers each (action_size), "
                f"low <= high; got {low.tolist()} and {high.tolist()}"
            )


class PhysicsView(types.SimpleNamespace):
    """What a task's functions see of the physics: ``qpos``, ``qvel``, ``ctrl`` and the fields
    the task lists; reading any other field raises an ``AttributeError`` that says how to list it."""

    def __getattr__(self, name: str) -> Any:  # only called for attributes that are not there
        if name.startswith("__"):
            raise AttributeError(name)
        have = ", ".join(sorted(vars(self)))
        import mujoco

        if not isinstance(getattr(mujoco.MjData, name, None), property):
            raise AttributeError(f"the physics has no field {name!r} (mujoco.MjData has none); the task sees {have}")
        raise AttributeError(
            f"the task reads the physics field {name!r}, which it does not list: add it to the task's `fields` "
            f"(read after a step and at reset; `fields_before` too where the reward reads it from the state before "
            f"the step), e.g. fields = ({name!r},). It sees {have}"
        )
