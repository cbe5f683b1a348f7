"""Tasks for ppo_jax: a functional env contract, wrappers and a registry.

>>> import envs
>>> env = envs.make("hopper", ctrl_cost_weight=1e-3)
>>> envs.names()
('halfcheetah', 'hopper', 'humanoid', 'humanoidstandup', 'pointmass', 'reacher')
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping
from typing import Any

from envs.base import Env, State
from envs.wrappers import wrap_for_eval, wrap_for_training

# name -> "module:Class"; imported on first use so that pure-JAX tests never
# pay for importing MuJoCo.
_REGISTRY: dict[str, str | Callable[..., Env]] = {
    "halfcheetah": "envs.halfcheetah:HalfCheetah",
    "hopper": "envs.hopper:Hopper",
    "reacher": "envs.reacher:Reacher",
    "humanoidstandup": "envs.humanoid:HumanoidStandup",
    "humanoid": "envs.humanoid:Humanoid",
    "pointmass": "envs.pointmass:PointMass",
}


# name -> the Gymnasium environment the task reproduces.
GYMNASIUM_IDS: dict[str, str] = {
    "halfcheetah": "HalfCheetah-v5",
    "hopper": "Hopper-v5",
    "reacher": "Reacher-v5",
    "humanoidstandup": "HumanoidStandup-v5",
    "humanoid": "Humanoid-v5",
}

#: Task options that configure MJX only (Gymnasium's constructors do not take them).
MJX_ONLY_OPTIONS = ("solver", "iterations", "ls_iterations")


def gymnasium_id(name: str) -> str:
    """The Gymnasium id of task ``name``; raises ``ValueError`` for tasks without one."""
    if name not in GYMNASIUM_IDS:
        raise ValueError(
            f"task {name!r} has no Gymnasium counterpart (those that do: {', '.join(sorted(GYMNASIUM_IDS))}); "
            "score it with --backend mjx"
        )
    return GYMNASIUM_IDS[name]


def names() -> tuple[str, ...]:
    """Names of every registered task, sorted."""
    return tuple(sorted(_REGISTRY))


def register(name: str, cls: str | Callable[..., Env]) -> None:
    """Registers a task class (or its ``"module:Class"`` path) under ``name``.

    A registered task can be trained by name like the built-in ones.
    """
    if name in _REGISTRY and _REGISTRY[name] != cls:
        raise ValueError(f"task {name!r} is already registered as {_REGISTRY[name]!r}")
    _REGISTRY[name] = cls


def get_class(name: str) -> Callable[..., Env]:
    """The class registered under ``name``; raises ``ValueError`` if unknown."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; available tasks: {', '.join(names())}")
    entry = _REGISTRY[name]
    if not isinstance(entry, str):
        return entry
    module, cls = entry.split(":")
    return getattr(importlib.import_module(module), cls)


def check_options(name: str, overrides: Mapping[str, Any]) -> None:
    """Raises ``ValueError`` listing the valid options if ``overrides`` names an unknown one."""
    params = inspect.signature(get_class(name).__init__).parameters
    unknown = sorted(set(overrides) - set(params))
    if unknown:
        valid = ", ".join(p for p in params if p != "self")
        raise ValueError(f"task {name!r} has no option {', '.join(unknown)}; its options are: {valid}")


def make(name: str, **overrides: Any) -> Env:
    """Builds the task ``name`` with constructor ``overrides``.

    Raises ``ValueError`` naming the task's valid options for an unknown
    override, and listing the tasks for an unknown name.
    """
    check_options(name, overrides)
    return get_class(name)(**overrides)


__all__ = [
    "Env",
    "State",
    "check_options",
    "get_class",
    "make",
    "names",
    "register",
    "wrap_for_eval",
    "wrap_for_training",
]
