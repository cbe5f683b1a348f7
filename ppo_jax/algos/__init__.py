"""The update rules ppo_jax trains with, behind one interface (:mod:`ppo_jax.algos.base`).

- ``ppo``: PPO's clipped surrogate, epochs of minibatch Adam (Schulman et al. 2017).
- ``a2c``: synchronous advantage actor-critic, one RMSprop step per rollout
  (Mnih et al. 2016, as Stable-Baselines3 defines it).
- ``trpo``: a natural-gradient policy step by conjugate gradient, in a KL trust
  region found by backtracking line search; the value function by Adam
  (Schulman et al. 2015, as sb3-contrib defines it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection

from ppo_jax.algos import a2c, ppo, trpo
from ppo_jax.algos.base import Algorithm
from ppo_jax.algos.fields import names_of_kind

#: The registry: name -> algorithm module (each satisfies :class:`~ppo_jax.algos.base.Algorithm`).
ALGORITHMS: dict[str, Algorithm] = {"ppo": ppo, "a2c": a2c, "trpo": trpo}  # modules, typed by the protocol


def names() -> tuple[str, ...]:
    return tuple(ALGORITHMS)


def get(name: str) -> Algorithm:
    """The module of algorithm ``name``; refuses an unknown one with the known names."""
    if name not in ALGORITHMS:
        raise ValueError(f"algo={name!r} is not an algorithm; available: {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]


def check_declarations(config: type, config_own: Collection[str]) -> None:
    """Refuses (``TypeError``) an algorithm whose declarations disagree with ``config``, the
    TrainConfig class (which calls this on import; ``config_own``: the fields it declares
    itself): each of the algorithm's own fields (its ``ConfigFields``) declared by it alone,
    unset (``None``) and given a default in its ``DEFAULTS``; its ``DEFAULTS`` of config fields;
    its ``TracedParams`` exactly the traced fields it reads, which are those it has a default
    of and those no algorithm has a default of."""
    names, traced = {f.name for f in dataclasses.fields(config)}, names_of_kind(config, "traced")
    declared = dict.fromkeys(config_own, "the config")
    everyones = {f for f in traced if not any(f in algo.DEFAULTS for algo in ALGORITHMS.values())}
    for name, algo in ALGORITHMS.items():
        for f in dataclasses.fields(algo.ConfigFields):
            if f.name in declared:
                raise TypeError(f"{name}.ConfigFields declares {f.name}, which {declared[f.name]} declares too")
            if f.default is not None or f.name not in algo.DEFAULTS:
                raise TypeError(f"{name}.ConfigFields.{f.name} must default to None, its default in {name}.DEFAULTS")
            declared[f.name] = name
        unknown = sorted(set(algo.DEFAULTS) - names)
        if unknown:
            raise TypeError(f"{name}.DEFAULTS names {unknown}, which are not config fields")
        holds, reads = set(algo.TracedParams.setting_names()), everyones | (set(traced) & set(algo.DEFAULTS))
        if holds != reads:
            raise TypeError(
                f"{name}.TracedParams holds {sorted(holds)}, but the traced fields {name} reads are {sorted(reads)}: "
                "give it a field for each traced field it has a default of, and none of another kind"
            )
