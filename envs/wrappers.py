"""Wrappers that turn an unbatched task into a batched training environment.

Composed in one place, :func:`wrap_for_training`::

    EpisodeStats(AutoReset(Batch(TimeLimit(task))))

Each wrapper has its own typed state that holds the inner state in ``inner``
and exposes ``obs``, ``reward``, ``terminated``, ``truncated`` and ``metrics``.
The states of ``AutoReset`` and ``EpisodeStats`` are batched: their arrays
carry a leading ``[num_envs]`` axis.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.base import Env, State


class Wrapper:
    """Forwards everything it does not override to the wrapped env."""

    def __init__(self, env: Any):
        self.env = env

    def __getattr__(self, name: str) -> Any:
        if name == "env":  # not set yet (e.g. during unpickling)
            raise AttributeError(name)
        return getattr(self.env, name)

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped


class _Delegates:
    """Reads the step's outcome from the wrapped state ``inner``."""

    inner: Any

    @property
    def obs(self) -> jax.Array:
        return self.inner.obs

    @property
    def reward(self) -> jax.Array:
        return self.inner.reward

    @property
    def terminated(self) -> jax.Array:
        return self.inner.terminated

    @property
    def metrics(self) -> Mapping[str, jax.Array]:
        return self.inner.metrics


# --------------------------------------------------------------------------- time limit


@struct.dataclass
class TimeLimitState(_Delegates):
    """A task state plus the number of steps taken since its reset."""

    inner: State
    steps: jax.Array  # int32[]
    truncated: jax.Array  # bool[]: this step hit the limit


class TimeLimit(Wrapper):
    """Marks ``truncated`` when an episode reaches ``max_steps`` steps.

    As in Gymnasium, an episode can be both terminated and truncated on its
    last step; consumers give termination priority (no bootstrap). A task that
    truncates an episode itself (``State.truncated``) is truncated here too.
    """

    def __init__(self, env: Env, max_steps: int):
        if max_steps < 1:
            raise ValueError(f"max_steps={max_steps} must be >= 1")
        super().__init__(env)
        self.max_steps = int(max_steps)

    def reset(self, key: jax.Array) -> TimeLimitState:
        inner = self.env.reset(key)
        return TimeLimitState(inner, jnp.zeros((), jnp.int32), jnp.zeros((), bool))

    def step(self, state: TimeLimitState, action: jax.Array) -> TimeLimitState:
        inner = self.env.step(state.inner, action)
        steps = state.steps + 1
        truncated = steps >= self.max_steps
        if inner.truncated is not None:
            truncated = truncated | inner.truncated
        return TimeLimitState(inner, steps, truncated)


# --------------------------------------------------------------------------- batching


def largest_divisor(num_envs: int, max_vmap: int) -> int:
    """The largest divisor of ``num_envs`` that is at most ``max_vmap``."""
    return max(d for d in range(1, min(num_envs, max_vmap) + 1) if num_envs % d == 0)


class Batch(Wrapper):
    """Runs ``num_envs`` copies of an unbatched env under ``jax.vmap``.

    ``reset`` takes one key and splits it into one key per environment. More
    than ``max_vmap`` environments (default: the task's ``max_vmap`` attribute,
    if it has one, e.g. :attr:`envs.mujoco.MujocoEnv.max_vmap`) are stepped as a
    ``lax.map`` over equal groups of at most that many; the results are the same.
    """

    def __init__(self, env: Any, num_envs: int, max_vmap: int | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs} must be >= 1")
        super().__init__(env)
        self.num_envs = int(num_envs)
        if max_vmap is None:
            max_vmap = getattr(env.unwrapped, "max_vmap", None)
        self.group_size = self.num_envs if max_vmap is None else largest_divisor(self.num_envs, max_vmap)

    def _map(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``jax.vmap(fn)(*args)`` over the leading axis, in groups of ``group_size``."""
        if self.group_size == self.num_envs:
            return jax.vmap(fn)(*args)
        groups = self.num_envs // self.group_size
        split = lambda x: x.reshape((groups, self.group_size) + x.shape[1:])  # noqa: E731
        out = jax.lax.map(lambda a: jax.vmap(fn)(*a), jax.tree.map(split, args))
        return jax.tree.map(lambda x: x.reshape((self.num_envs,) + x.shape[2:]), out)

    def reset(self, key: jax.Array) -> Any:
        return self._map(self.env.reset, jax.random.split(key, self.num_envs))

    def reset_each(self, keys: jax.Array) -> Any:
        """Resets with one key per environment (``keys: uint32[num_envs, 2]``)."""
        return self._map(self.env.reset, keys)

    def step(self, state: Any, action: jax.Array) -> Any:
        return self._map(self.env.step, state, action)


# --------------------------------------------------------------------------- auto-reset


@struct.dataclass
class AutoResetState:
    """Batched state after a step with auto-reset.

    ``inner`` already holds the reset state of every environment whose episode
    ended on this step, so ``obs`` is the first observation of the next
    episode there; ``final_obs`` is always the observation the step really
    produced (equal to ``obs`` where the episode goes on).
    """

    inner: Any
    pool: Any  # the state each environment's next episode starts from (drawn ahead by ``refresh``)
    used: jax.Array  # bool[B]: the pool entry started an episode since the last ``refresh``
    key: jax.Array  # uint32[B, 2]: each environment's reset keys are drawn from its own
    reward: jax.Array  # [B]
    terminated: jax.Array  # bool[B]
    truncated: jax.Array  # bool[B]
    final_obs: jax.Array  # [B, obs_size]
    metrics: Mapping[str, jax.Array]  # each [B]

    @property
    def obs(self) -> jax.Array:
        return self.inner.obs

    @property
    def done(self) -> jax.Array:
        return self.terminated | self.truncated


def _select(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Per-environment ``where`` over two batched pytrees of the same structure."""

    def pick(a: jax.Array, b: jax.Array) -> jax.Array:
        m = jnp.reshape(mask, mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree.map(pick, on_true, on_false)


class AutoReset(Wrapper):
    """Resets finished episodes of a batched env, keeping the real final obs.

    Reset states are drawn ahead: the state keeps a pool of one fresh reset
    state per environment, and a step where an episode ends copies that
    environment's entry in (a select, no physics). :meth:`refresh` draws new
    entries for the environments that used theirs; the rollout calls it once
    per rollout, so the batch-wide reset (for MJX tasks a ``mjx.forward`` of
    every environment) runs at most once per rollout instead of on every step
    where some episode ends, and not at all while no episode ended. Each
    entry comes from a fresh key, so episodes start from new random states;
    an environment whose episode ends twice between two refreshes starts both
    from the same state.

    Every environment draws its keys from its own stream, so every leaf of the
    state is batched (the env axis first) and a slice of the batch is a valid
    state of a smaller batch: the trainer shards the batch over devices that way.
    """

    def __init__(self, env: Batch):
        super().__init__(env)

    def reset(self, key: jax.Array) -> AutoResetState:
        key, reset_key, pool_key = jax.random.split(key, 3)
        inner = self.env.reset(reset_key)
        pool = self.env.reset(pool_key)
        key = jax.random.split(key, self.num_envs)
        zeros = jnp.zeros(self.num_envs, jnp.float32)
        flags = jnp.zeros(self.num_envs, bool)
        metrics = {k: jnp.zeros_like(v) for k, v in inner.metrics.items()}
        return AutoResetState(inner, pool, flags, key, zeros, flags, flags, inner.obs, metrics)

    def refresh(self, state: AutoResetState) -> AutoResetState:
        """Draws new pool entries where they were used; costs nothing when none was."""
        keys = jax.vmap(jax.random.split)(state.key)  # [B, 2, 2]
        key, reset_keys = keys[:, 0], keys[:, 1]

        def draw(pool: Any) -> Any:
            return _select(state.used, self.env.reset_each(reset_keys), pool)

        pool = jax.lax.cond(jnp.any(state.used), draw, lambda p: p, state.pool)
        return state.replace(pool=pool, used=jnp.zeros_like(state.used), key=key)

    def step(self, state: AutoResetState, action: jax.Array) -> AutoResetState:
        stepped = self.env.step(state.inner, action)
        done = stepped.terminated | stepped.truncated
        inner = jax.lax.cond(jnp.any(done), lambda s: _select(done, state.pool, s), lambda s: s, stepped)
        return AutoResetState(
            inner=inner,
            pool=state.pool,
            used=state.used | done,
            key=state.key,
            reward=stepped.reward,
            terminated=stepped.terminated,
            truncated=stepped.truncated,
            final_obs=stepped.obs,
            metrics=dict(stepped.metrics),
        )


# --------------------------------------------------------------------------- statistics


@struct.dataclass
class EpisodeStatsState(_Delegates):
    """Batched state with running and completed episode statistics.

    ``completed`` marks environments whose episode ended on this step;
    ``completed_return`` and ``completed_length`` hold that episode's
    undiscounted return and length there (zero elsewhere).
    """

    inner: AutoResetState
    episode_return: jax.Array  # [B] running, of the episode in progress
    episode_length: jax.Array  # int32[B]
    completed: jax.Array  # bool[B]
    completed_return: jax.Array  # [B]
    completed_length: jax.Array  # int32[B]

    @property
    def final_obs(self) -> jax.Array:
        return self.inner.final_obs

    @property
    def truncated(self) -> jax.Array:
        return self.inner.truncated


class EpisodeStats(Wrapper):
    """Tracks the undiscounted return and length of each episode."""

    def reset(self, key: jax.Array) -> EpisodeStatsState:
        inner = self.env.reset(key)
        zeros = jnp.zeros(self.num_envs, jnp.float32)
        izeros = jnp.zeros(self.num_envs, jnp.int32)
        flags = jnp.zeros(self.num_envs, bool)
        return EpisodeStatsState(inner, zeros, izeros, flags, zeros, izeros)

    def refresh(self, state: EpisodeStatsState) -> EpisodeStatsState:
        """:meth:`AutoReset.refresh` of the wrapped state."""
        return state.replace(inner=self.env.refresh(state.inner))

    def step(self, state: EpisodeStatsState, action: jax.Array) -> EpisodeStatsState:
        inner = self.env.step(state.inner, action)
        ret = state.episode_return + inner.reward
        length = state.episode_length + 1
        done = inner.terminated | inner.truncated
        return EpisodeStatsState(
            inner=inner,
            episode_return=jnp.where(done, 0.0, ret),
            episode_length=jnp.where(done, 0, length),
            completed=done,
            completed_return=jnp.where(done, ret, 0.0),
            completed_length=jnp.where(done, length, 0),
        )


def wrap_for_training(
    env: Env, num_envs: int, episode_length: int | None = None, max_vmap: int | None = None
) -> EpisodeStats:
    """The batched, auto-resetting, time-limited env the trainer steps.

    Args:
      env: an unbatched task.
      num_envs: number of parallel environments.
      episode_length: time limit; the task's own (Gymnasium's) when ``None``.
      max_vmap: most environments per ``jax.vmap`` (see :class:`Batch`; default: the task's).
    """
    limit = env.episode_length if episode_length is None else episode_length
    return EpisodeStats(AutoReset(Batch(TimeLimit(env, limit), num_envs, max_vmap)))


def wrap_for_eval(env: Env, num_envs: int, episode_length: int | None = None, max_vmap: int | None = None) -> Batch:
    """A batched, time-limited env without auto-reset, for evaluation."""
    limit = env.episode_length if episode_length is None else episode_length
    return Batch(TimeLimit(env, limit), num_envs, max_vmap)
