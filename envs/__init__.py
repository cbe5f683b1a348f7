"""Tasks for ppo_jax: a functional env contract, wrappers and a registry.

>>> import envs
>>> env = envs.make("hopper", ctrl_cost_weight=1e-3)                # MJX physics (any device)
>>> env = envs.make("hopper", backend="native")                      # MuJoCo's C engine (CPU)
>>> envs.make("Walker2d-v5", backend="native")                     # a Gymnasium id names its task
>>> envs.make("examples/puck.py:Puck")                               # a task of one's own, by its path
>>> envs.names()[:4]
('ant', 'halfcheetah', 'hopper', 'humanoid')
"""

from __future__ import annotations

import difflib
import importlib
import importlib.util
import inspect
import os
import sys
from collections.abc import Callable, Mapping
from typing import Any

from envs.base import Env, State
from envs.wrappers import wrap_for_eval, wrap_for_training

# name -> "module:Class"; imported on first use so that pure-JAX tests never
# pay for importing MuJoCo.
_REGISTRY: dict[str, str | Callable[..., Env]] = {
    "halfcheetah": "envs.halfcheetah:HalfCheetah",
    "hopper": "envs.hopper:Hopper",
    "walker2d": "envs.walker2d:Walker2d",
    "ant": "envs.ant:Ant",
    "swimmer": "envs.swimmer:Swimmer",
    "reacher": "envs.reacher:Reacher",
    "pusher": "envs.pusher:Pusher",
    "inverted_pendulum": "envs.pendulum:InvertedPendulum",
    "inverted_double_pendulum": "envs.pendulum:InvertedDoublePendulum",
    "humanoidstandup": "envs.humanoid:HumanoidStandup",
    "humanoid": "envs.humanoid:Humanoid",
    "pointmass": "envs.pointmass:PointMass",
}


# name -> the Gymnasium environment the task reproduces.
GYMNASIUM_IDS: dict[str, str] = {
    "halfcheetah": "HalfCheetah-v5",
    "hopper": "Hopper-v5",
    "walker2d": "Walker2d-v5",
    "ant": "Ant-v5",
    "swimmer": "Swimmer-v5",
    "reacher": "Reacher-v5",
    "pusher": "Pusher-v5",
    "inverted_pendulum": "InvertedPendulum-v5",
    "inverted_double_pendulum": "InvertedDoublePendulum-v5",
    "humanoidstandup": "HumanoidStandup-v5",
    "humanoid": "Humanoid-v5",
}

#: The physics backends of the MuJoCo tasks (see ``envs.mujoco``).
BACKENDS = ("mjx", "native")
#: What ``backend`` may be given as: a backend, or ``"auto"`` (see :func:`resolve_backend`).
BACKEND_CHOICES = ("auto", *BACKENDS)

#: Options of every MuJoCo task that configure its physics backend (Gymnasium's constructors do not take them).
PHYSICS_OPTIONS = ("solver", "iterations", "ls_iterations", "cone", "threads")


def check_backend(backend: str) -> None:
    """Raises ``ValueError`` naming the backends for an unknown one (``"auto"`` is known)."""
    if backend not in BACKEND_CHOICES:
        raise ValueError(
            f"unknown physics backend {backend!r}; use 'auto' (native on a CPU, mjx on an accelerator), "
            "'mjx' (MuJoCo's JAX port: any device, GPUs included) or 'native' (MuJoCo's C engine: the fast one on a CPU)"
        )


def resolve_backend(backend: str) -> tuple[str, str]:
    """``(backend, why)``: ``"auto"`` becomes ``"native"`` where JAX runs on the CPU (MuJoCo's
    C engine is several times faster than MJX there) and ``"mjx"`` where it sees an
    accelerator (MJX runs on it; the native engine cannot); any other backend is kept.
    Starts JAX's backends, so with several processes call it after ``jax.distributed``."""
    check_backend(backend)
    if backend != "auto":
        return backend, f"backend {backend!r} as given"
    import jax

    platform = jax.default_backend()
    if platform == "cpu":
        return "native", "--backend auto: JAX sees no accelerator, and MuJoCo's C engine is the fast one on a CPU"
    return "mjx", f"--backend auto: JAX runs on {platform}, where MJX runs and MuJoCo's C engine cannot"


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


def _key(name: str) -> str:
    """``name`` without case, ``-``, ``_`` or spaces: ``InvertedPendulum`` and ``inverted_pendulum`` meet."""
    return "".join(c for c in name.lower() if c.isalnum())


def canonical(name: str) -> str:
    """The registered task that ``name`` means: a task's name, a Gymnasium id of one of our
    tasks (``"Walker2d-v5"``, any case), or a task's name spelled without its case or
    underscores (``"InvertedPendulum"``).

    Raises ``ValueError`` for anything else, naming the closest tasks and ids; a
    Gymnasium id of another version (``"Hopper-v4"``) is told which version is ours.
    """
    if name in _REGISTRY:
        return name
    if ":" in name:
        return _register_path(name)
    by_id = {gym_id.lower(): task for task, gym_id in GYMNASIUM_IDS.items()}
    if name.lower() in by_id:
        return by_id[name.lower()]
    spelled = [task for task in _REGISTRY if _key(task) == _key(name)]  # InvertedPendulum, inverted-pendulum
    if len(spelled) == 1:
        return spelled[0]
    base, dash, version = name.rpartition("-")
    if dash and version.lower().startswith("v") and version[1:].isdigit():
        for task, gym_id in GYMNASIUM_IDS.items():
            if _key(gym_id.rpartition("-")[0]) == _key(base):
                raise ValueError(
                    f"unknown task {name!r}: the {task} task is Gymnasium's {gym_id} (its model file, rewards and "
                    f"observation), not {version}; use --env {task} or --env {gym_id}"
                )
    choices = {_key(n): n for n in _REGISTRY} | {_key(i): i for i in GYMNASIUM_IDS.values()}
    close = difflib.get_close_matches(_key(name), list(choices), n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(repr(choices[c]) for c in close)}?" if close else "."
    raise ValueError(
        f"unknown task {name!r}{hint} The tasks are {', '.join(names())}, and the Gymnasium ids "
        f"{', '.join(GYMNASIUM_IDS[n] for n in sorted(GYMNASIUM_IDS))} name theirs"
    )


def register(name: str, cls: str | Callable[..., Env]) -> None:
    """Registers a task class (or its ``"module:Class"`` path) under ``name``.

    A registered task can be trained by name like the built-in ones.
    """
    if name in _REGISTRY and _REGISTRY[name] != cls:
        raise ValueError(f"task {name!r} is already registered as {_REGISTRY[name]!r}")
    _REGISTRY[name] = cls


def _register_path(path: str) -> str:
    """Registers the task class at ``path``, ``"package.module:Class"`` or ``"dir/file.py:Class"``
    (a user's task, e.g. ``--env examples/puck.py:Puck``), under ``path`` itself, so that a run's
    config.json names it the same way in any later process; returns ``path``."""
    where, _, attr = path.rpartition(":")
    example = "--env my_tasks.py:MyTask or --env my_package.my_tasks:MyTask"
    if not where or not attr.isidentifier():
        raise ValueError(f"task {path!r} is not a task name or a path to a task class ({example})")
    if where.endswith(".py"):
        file = os.path.abspath(where)
        if not os.path.isfile(file):
            raise ValueError(f"task {path!r}: there is no file {file}")
        key = "ppo_jax_task_" + "".join(c if c.isalnum() else "_" for c in file)
        module = sys.modules.get(key)
        if module is None:
            spec = importlib.util.spec_from_file_location(key, file)
            module = importlib.util.module_from_spec(spec)
            sys.modules[key] = module
            try:
                spec.loader.exec_module(module)
            except BaseException:
                del sys.modules[key]
                raise
    else:
        try:
            module = importlib.import_module(where)
        except ModuleNotFoundError as err:
            raise ValueError(
                f"task {path!r}: cannot import {where!r} ({err}); put its directory on PYTHONPATH, or give the "
                f"file's path ({example})"
            ) from None
    cls = getattr(module, attr, None)
    if not (isinstance(cls, type) and issubclass(cls, Env)):
        tasks = sorted(
            k
            for k, v in vars(module).items()
            if isinstance(v, type) and issubclass(v, Env) and v.__module__ == module.__name__
        )
        raise ValueError(
            f"task {path!r}: {where} has no task class {attr!r} (an envs.Env subclass, e.g. of "
            f"envs.mujoco.MujocoEnv); its task classes: {', '.join(tasks) or 'none'}"
        )
    _REGISTRY[path] = cls
    return path


def get_class(name: str) -> Callable[..., Env]:
    """The class registered under ``name`` (or the Gymnasium id of one, :func:`canonical`);
    raises ``ValueError`` if unknown."""
    entry = _REGISTRY[canonical(name)]
    if not isinstance(entry, str):
        return entry
    module, cls = entry.split(":")
    return getattr(importlib.import_module(module), cls)


def options(name: str) -> tuple[str, ...]:
    """The constructor options of task ``name`` (a MuJoCo task's physics options included)."""
    cls = get_class(name)
    params = inspect.signature(cls.__init__).parameters.values()
    own = tuple(p.name for p in params if p.name != "self" and p.kind is not inspect.Parameter.VAR_KEYWORD)
    return own + tuple(getattr(cls, "physics_options", ()))


def check_options(name: str, overrides: Mapping[str, Any]) -> None:
    """Raises ``ValueError`` listing the valid options if ``overrides`` names an unknown one."""
    valid = options(name)
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        hint = " (choose the physics with backend=..., --backend on the command line)" if "backend" in unknown else ""
        raise ValueError(f"task {name!r} has no option {', '.join(unknown)}{hint}; its options are: {', '.join(valid)}")


def is_mujoco(name: str) -> bool:
    """Whether task ``name`` is simulated by MuJoCo (and so has a physics backend)."""
    return hasattr(get_class(name), "physics_options")


def make(name: str, backend: str = "mjx", **overrides: Any) -> Env:
    """Builds the task ``name`` on physics ``backend`` with constructor ``overrides``.

    ``backend`` is ``"mjx"`` (MuJoCo's JAX port: any device, GPUs included),
    ``"native"`` (MuJoCo's C engine through ``mujoco.batch``: the fast one on a
    CPU, and Gymnasium's physics exactly) or ``"auto"`` (:func:`resolve_backend`); pure-JAX tasks (``pointmass``) are the
    same on both. Raises ``ValueError`` for an unknown backend, naming the task's
    valid options for an unknown override, and listing the tasks for an unknown name.
    """
    backend = resolve_backend(backend)[0]
    check_options(name, overrides)
    cls = get_class(name)
    return cls(backend=backend, **overrides) if is_mujoco(name) else cls(**overrides)


__all__ = [
    "Env",
    "State",
    "BACKENDS",
    "BACKEND_CHOICES",
    "PHYSICS_OPTIONS",
    "check_backend",
    "check_options",
    "get_class",
    "is_mujoco",
    "make",
    "names",
    "options",
    "register",
    "resolve_backend",
    "wrap_for_eval",
    "wrap_for_training",
]
