"""The update rules ppo_jax trains with, behind one interface (:mod:`ppo_jax.algos.base`).

- ``ppo``: PPO's clipped surrogate, epochs of minibatch Adam (Schulman et al. 2017).
- ``a2c``: synchronous advantage actor-critic, one RMSprop step per rollout
  (Mnih et al. 2016, as Stable-Baselines3 defines it).
- ``trpo``: a natural-gradient policy step by conjugate gradient, in a KL trust
  region found by backtracking line search; the value function by Adam
  (Schulman et al. 2015, as sb3-contrib defines it).
"""

from __future__ import annotations

from ppo_jax.algos import a2c, ppo, trpo
from ppo_jax.algos.base import Algorithm

#: The registry: name -> algorithm module (each satisfies :class:`~ppo_jax.algos.base.Algorithm`).
ALGORITHMS: dict[str, Algorithm] = {"ppo": ppo, "a2c": a2c, "trpo": trpo}  # modules, typed by the protocol


def names() -> tuple[str, ...]:
    return tuple(ALGORITHMS)


def get(name: str) -> Algorithm:
    """The module of algorithm ``name``; refuses an unknown one with the known names."""
    if name not in ALGORITHMS:
        raise ValueError(f"algo={name!r} is not an algorithm; available: {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]
