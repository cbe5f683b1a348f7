"""The deterministic policy and a pure evaluator on the batched task."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

import envs
from ppo_jax.core.networks import Networks
from ppo_jax.core.normalize import RunningStats, network_input


def make_policy(
    networks: Networks, normalize_observations: bool
) -> Callable[[Any, RunningStats, jax.Array], jax.Array]:
    """``policy(policy_params, obs_stats, obs) -> action``: the Gaussian's mean mapped into the action box."""

    def policy(policy_params: Any, stats: RunningStats, obs: jax.Array) -> jax.Array:
        mean, _ = networks.policy.apply(policy_params, network_input(normalize_observations, stats, obs))
        return networks.box.to_env(mean)

    return policy


@struct.dataclass
class EpisodeStats:
    """The undiscounted returns and lengths of the evaluator's episodes, one per environment: ``[E]`` arrays."""

    returns: jax.Array
    lengths: jax.Array


def make_evaluator(
    task: envs.Env,
    networks: Networks,
    num_episodes: int,
    normalize_observations: bool,
    episode_length: int | None = None,
    max_vmap: int | None = None,
) -> Callable[[Any, RunningStats, jax.Array], EpisodeStats]:
    """``play(policy_params, obs_stats, key) -> EpisodeStats``: one full episode in each of ``num_episodes`` envs.

    Each episode ends at its first termination or at the time limit; steps after
    that are not counted. ``max_vmap``: most envs per ``jax.vmap`` (default: the task's).
    """
    env = envs.wrap_for_eval(task, num_episodes, episode_length, max_vmap)
    policy = make_policy(networks, normalize_observations)
    horizon = env.max_steps

    def play(policy_params: Any, stats: RunningStats, key: jax.Array) -> EpisodeStats:
        def step(carry, _):
            state, alive, ret, length = carry
            state = env.step(state, policy(policy_params, stats, state.obs))
            ret = ret + jnp.where(alive, state.reward, 0.0)
            length = length + alive.astype(jnp.int32)
            alive = alive & ~(state.terminated | state.truncated)
            return (state, alive, ret, length), None

        state = env.reset(key)
        init = (state, jnp.ones(num_episodes, bool), jnp.zeros(num_episodes), jnp.zeros(num_episodes, jnp.int32))
        (_, _, ret, length), _ = jax.lax.scan(step, init, None, length=horizon)
        return EpisodeStats(ret, length)

    return play
