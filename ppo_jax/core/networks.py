"""Policy and value networks, and the Gaussian action distribution.

The policy outputs the mean (and, optionally, the log-std) of a diagonal
Gaussian over *raw* actions ``u``. The env receives
``clip(u, low, high)`` or, with ``squash``, ``low + (tanh(u) + 1) / 2 * (high - low)``.
The rollout stores ``u``, so log-probabilities never invert a tanh.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ppo_jax.core.normalize import RunningStats, normalize

ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu, "silu": nn.silu, "elu": nn.elu}
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class MLP(nn.Module):
    """Dense layers with orthogonal init; the last layer is linear."""

    hidden: Sequence[int]
    out: int
    activation: str = "tanh"
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = act(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class GaussianPolicy(nn.Module):
    """Maps a (normalised) observation to ``(mean, log_std)`` of a diagonal Gaussian."""

    action_size: int
    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"
    init_log_std: float = 0.0
    state_dependent_std: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.state_dependent_std:
            out = MLP(self.hidden, 2 * self.action_size, self.activation, out_scale=0.01)(obs)
            mean, log_std = jnp.split(out, 2, axis=-1)
            log_std = log_std + self.init_log_std
        else:
            mean = MLP(self.hidden, self.action_size, self.activation, out_scale=0.01)(obs)
            log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_size,))
            log_std = jnp.broadcast_to(log_std, mean.shape)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class ValueNet(nn.Module):
    """Maps a (normalised) observation to a scalar state value."""

    hidden: Sequence[int] = (64, 64)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1, self.activation, out_scale=1.0)(obs)[..., 0]


# --------------------------------------------------------------------------- distribution

_LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, u: jax.Array) -> jax.Array:
    """Log-density of raw actions ``u`` under ``N(mean, exp(log_std)^2)``, summed over the last axis."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of the diagonal Gaussian, summed over the last axis."""
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


def squash_log_det(u: jax.Array) -> jax.Array:
    """``sum log |d tanh(u) / du|``, computed stably as ``2 (log 2 - u - softplus(-2u))``."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


@struct.dataclass
class ActionBox:
    """The env's action bounds and how raw actions map into them."""

    low: jax.Array
    high: jax.Array
    squash: bool = struct.field(pytree_node=False, default=False)

    @classmethod
    def create(cls, low: np.ndarray, high: np.ndarray, squash: bool) -> ActionBox:
        return cls(jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32), squash)

    def to_env(self, u: jax.Array) -> jax.Array:
        """Raw action -> env action inside ``[low, high]``."""
        if self.squash:
            return self.low + 0.5 * (jnp.tanh(u) + 1.0) * (self.high - self.low)
        return jnp.clip(u, self.low, self.high)

    def log_prob(self, mean: jax.Array, log_std: jax.Array, u: jax.Array) -> jax.Array:
        """Log-probability of the raw action; includes the tanh Jacobian when squashing.

        (The constant log-scale of the affine map to ``[low, high]`` is left
        out: it cancels in every ratio.)
        """
        logp = gaussian_log_prob(mean, log_std, u)
        return logp - squash_log_det(u) if self.squash else logp

    def entropy(self, log_std: jax.Array) -> jax.Array:
        """Entropy of the Gaussian over raw actions (for ``squash``, of the pre-tanh Gaussian)."""
        return gaussian_entropy(log_std)


@struct.dataclass
class Networks:
    """The two flax modules, the action box and whether they read normalised observations;
    no parameters. The one place the networks are applied to observations."""

    policy: GaussianPolicy = struct.field(pytree_node=False)
    value: ValueNet = struct.field(pytree_node=False)
    box: ActionBox
    normalize_observations: bool = struct.field(pytree_node=False, default=True)

    def inputs(self, obs_stats: RunningStats, obs: jax.Array) -> jax.Array:
        """``obs`` as the networks see it (normalised by ``obs_stats``, or raw)."""
        return normalize(obs_stats, obs) if self.normalize_observations else obs

    def gaussian(self, policy_params: Any, obs_stats: RunningStats, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(mean, log_std)`` of the policy's Gaussian over raw actions."""
        return self.policy.apply(policy_params, self.inputs(obs_stats, obs))

    def act(self, policy_params: Any, obs_stats: RunningStats, obs: jax.Array) -> jax.Array:
        """The deterministic action: the Gaussian's mean mapped into the action box."""
        return self.box.to_env(self.gaussian(policy_params, obs_stats, obs)[0])

    def value_of(self, value_params: Any, obs_stats: RunningStats, obs: jax.Array) -> jax.Array:
        """The value network's estimate ``V(obs)``."""
        return self.value.apply(value_params, self.inputs(obs_stats, obs))


def make_networks(cfg: Any, action_size: int, action_low: np.ndarray, action_high: np.ndarray) -> Networks:
    """Builds the networks a :class:`~ppo_jax.config.TrainConfig` describes."""
    policy = GaussianPolicy(
        action_size=action_size,
        hidden=tuple(cfg.policy_hidden),
        activation=cfg.activation,
        init_log_std=cfg.init_log_std,
        state_dependent_std=cfg.state_dependent_std,
    )
    value = ValueNet(hidden=tuple(cfg.value_hidden), activation=cfg.activation)
    box = ActionBox.create(action_low, action_high, cfg.squash)
    return Networks(policy, value, box, bool(cfg.normalize_observations))
