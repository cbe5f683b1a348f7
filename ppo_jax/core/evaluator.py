"""A pure evaluator of the deterministic policy on the batched task."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

import envs
from ppo_jax.core.networks import Networks
from ppo_jax.core.normalize import RunningStats


@struct.dataclass
class EvalEpisodes:
    """The undiscounted returns and lengths of the evaluator's episodes, one per environment: ``[E]`` arrays."""

    returns: jax.Array
    lengths: jax.Array


def make_evaluator(
    task: envs.Env,
    networks: Networks,
    num_episodes: int,
    episode_length: int | None = None,
    max_vmap: int | None = None,
) -> Callable[[Any, RunningStats, jax.Array], EvalEpisodes]:
    """``play(policy_params, obs_stats, key) -> EvalEpisodes``: one full episode in each of ``num_episodes`` envs.

    Each episode ends at its first termination or at the time limit; steps after
    that are not counted. ``max_vmap``: most envs per ``jax.vmap`` (default: the task's).
    """
    env = envs.wrap_for_eval(task, num_episodes, episode_length, max_vmap)
    horizon = env.max_steps

    def play(policy_params: Any, stats: RunningStats, key: jax.Array) -> EvalEpisodes:
        def step(carry, _):
            state, alive, ret, length = carry
            state = env.step(state, networks.act(policy_params, stats, state.obs))
            ret = ret + jnp.where(alive, state.reward, 0.0)
            length = length + alive.astype(jnp.int32)
            alive = alive & ~(state.terminated | state.truncated)
            return (state, alive, ret, length), None

        state = env.reset(key)
        init = (state, jnp.ones(num_episodes, bool), jnp.zeros(num_episodes), jnp.zeros(num_episodes, jnp.int32))
        (_, _, ret, length), _ = jax.lax.scan(step, init, None, length=horizon)
        return EvalEpisodes(ret, length)

    return play
