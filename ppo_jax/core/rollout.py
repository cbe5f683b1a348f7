"""Rollout: ``lax.scan`` of the policy and the batched env step."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from ppo_jax.core.networks import Networks
from ppo_jax.core.normalize import RunningStats


@struct.dataclass
class Transition:
    """One rollout, time-major: every array is ``[T, B, ...]``."""

    obs: jax.Array  # [T, B, D] observation the action was chosen from
    raw_action: jax.Array  # [T, B, A] pre-clip / pre-tanh Gaussian sample
    log_prob: jax.Array  # [T, B] behaviour log-probability of raw_action
    reward: jax.Array  # [T, B]
    terminated: jax.Array  # bool[T, B]
    truncated: jax.Array  # bool[T, B]
    final_obs: jax.Array  # [T, B, D] the observation the step produced (before any reset)


@struct.dataclass
class EpisodeSums:
    """Completed-episode statistics summed over a rollout (divide by ``count``)."""

    count: jax.Array
    return_sum: jax.Array
    length_sum: jax.Array
    metric_sums: dict[str, jax.Array]  # per-step env metrics summed over all steps


def make_rollout(env: Any, networks: Networks, unroll_length: int) -> Callable[..., Any]:
    """Builds ``rollout(policy_params, stats, env_state, key) -> (env_state, Transition, EpisodeSums)``.

    ``env`` is the batched training env of :func:`envs.wrap_for_training`.
    """

    def act(policy_params: Any, stats: RunningStats, obs: jax.Array, key: jax.Array):
        """One stochastic act: ``(raw_action, log_prob, env_action)``."""
        mean, log_std = networks.gaussian(policy_params, stats, obs)
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
        return u, networks.box.log_prob(mean, log_std, u), networks.box.to_env(u)

    def step(carry: tuple[Any, jax.Array], _: None, policy_params: Any, stats: RunningStats):
        env_state, key = carry
        key, act_key = jax.random.split(key)
        obs = env_state.obs
        u, logp, action = act(policy_params, stats, obs, act_key)
        nxt = env.step(env_state, action)
        tr = Transition(obs, u, logp, nxt.reward, nxt.terminated, nxt.truncated, nxt.final_obs)
        done = nxt.completed.astype(jnp.float32)
        sums = EpisodeSums(
            count=jnp.sum(done),
            return_sum=jnp.sum(nxt.completed_return),
            length_sum=jnp.sum(nxt.completed_length).astype(jnp.float32),
            metric_sums={k: jnp.sum(v) for k, v in nxt.metrics.items()},
        )
        return (nxt, key), (tr, sums)

    def rollout(policy_params: Any, stats: RunningStats, env_state: Any, key: jax.Array):
        env_state = env.refresh(env_state)  # reset states for this rollout's episode ends
        (env_state, _), (transitions, sums) = jax.lax.scan(
            lambda c, x: step(c, x, policy_params, stats), (env_state, key), None, length=unroll_length
        )
        return env_state, transitions, jax.tree.map(lambda x: jnp.sum(x, 0), sums)

    return rollout
