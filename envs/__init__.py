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
    C engine is the faster there: docs/BENCHMARKS.md) and ``"mjx"`` where it sees an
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
    underscores (``"InvertedPendulum"``); or a task's path (``dir/file.py:Class``,
    ``module:Class``), returned as it is once its form is checked: nothing is read or
    imported here (:func:`get_class` imports it, where trusted).

    Raises ``ValueError`` for anything else, naming the closest tasks and ids; a
    Gymnasium id of another version (``"Hopper-v4"``) is told which version is ours.
    """
    if name in _REGISTRY:
        return name
    if ":" in name:  # a task's path: its form is checked, nothing is imported (get_class does, if trusted)
        _split_path(name)
        return name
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
    # The registered names, not the paths imported in this process (a path is never misspelled into one).
    registered = [n for n in names() if ":" not in n]
    choices = {_key(n): n for n in registered} | {_key(i): i for i in GYMNASIUM_IDS.values()}
    close = difflib.get_close_matches(_key(name), list(choices), n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(repr(choices[c]) for c in close)}?" if close else "."
    raise ValueError(
        f"unknown task {name!r}{hint} The tasks are {', '.join(registered)}, and the Gymnasium ids "
        f"{', '.join(GYMNASIUM_IDS[n] for n in sorted(GYMNASIUM_IDS))} name theirs"
    )


def register(name: str, cls: str | Callable[..., Env]) -> None:
    """Registers a task class (or its ``"module:Class"`` path) under ``name``.

    A registered task can be trained by name like the built-in ones; a path given here is
    trusted (:func:`trust`), since the caller named it.
    """
    if name in _REGISTRY and _REGISTRY[name] != cls:
        raise ValueError(f"task {name!r} is already registered as {_REGISTRY[name]!r}")
    if isinstance(cls, str):
        trust(cls)
    _REGISTRY[name] = cls


class UntrustedTask(ValueError):
    """A task path read from a file (a run's config.json, a sweep's sweep.json) that nobody in
    this process trusted: importing it would run its code (see :func:`trust`)."""


#: Keys (:func:`_trust_key`) of the task paths trusted in this process, and of those read
#: from a file and not trusted. A path in neither was named by the code that uses it (a
#: ``TrainConfig(env=...)`` or ``envs.make(path)`` of one's own), and so is trusted.
_TRUSTED: set[str] = set()
_DISTRUSTED: set[str] = set()

_PATH_EXAMPLE = "--env my_tasks.py:MyTask or --env my_package.my_tasks:MyTask"


def is_path(name: str) -> bool:
    """Whether ``name`` names a task by its path (``dir/file.py:Class``, ``module:Class``)
    rather than by a registered name."""
    return ":" in name and name not in _REGISTRY


def _split_path(path: str) -> tuple[str, str]:
    """``(file or module, class name)`` of a task path, its form checked (nothing read or imported)."""
    where, _, attr = path.rpartition(":")
    if not where or not attr.isidentifier():
        raise ValueError(f"task {path!r} is not a task name or a path to a task class ({_PATH_EXAMPLE})")
    return where, attr


def _trust_key(path: str) -> str:
    """One spelling of a task path: a file's absolute path (a relative one is relative to the
    current directory, as when it is imported), or the module's dotted name."""
    where, attr = _split_path(path)
    return f"{os.path.abspath(where)}:{attr}" if where.endswith(".py") else path


def trust(path: str) -> None:
    """Lets the task at ``path`` (``dir/file.py:Class`` or ``module:Class``) be imported in this
    process, although it was read from a file: a run directory that names a task of one's own
    never imports it by itself (``ppo_jax.load(run, trust_task=True)`` and the commands'
    ``--trust-task`` call this). A registered name needs no trust and is left as it is."""
    if not is_path(path):
        return
    key = _trust_key(path)
    _TRUSTED.add(key)
    _DISTRUSTED.discard(key)


def distrust(path: str) -> None:
    """Marks a task path as read from a file (``TrainConfig.load``): until :func:`trust` is
    called for it, finding its class raises :class:`UntrustedTask` instead of importing it.
    A path already trusted in this process stays trusted; a registered name, and a path of
    a wrong form (which is never imported), are left as they are."""
    if not is_path(path):
        return
    try:
        key = _trust_key(path)
    except ValueError:
        return
    if key not in _TRUSTED:
        _DISTRUSTED.add(key)


def is_trusted(name: str) -> bool:
    """Whether the class of ``name`` may be imported: a registered name or Gymnasium id, or a path
    not read from a file or trusted since (:func:`trust`)."""
    return not is_path(name) or _trust_key(name) not in _DISTRUSTED


def require_trusted(name: str) -> None:
    """Raises :class:`UntrustedTask`, saying what to pass, unless :func:`is_trusted`."""
    if is_trusted(name):
        return
    where, _ = _split_path(name)
    what = f"the task file {os.path.abspath(where)}" if where.endswith(".py") else f"the task module {where}"
    raise UntrustedTask(
        f"the run names {what} (env={name!r}), and importing it runs its code, which a run directory "
        f"never does by itself; if you trust it, pass --env {name} (the same path) or --trust-task to import "
        f"it (in Python: envs.trust({name!r}), or trust_task=True)"
    )


def _import_path(path: str) -> Callable[..., Env]:
    """Imports the task class at ``path``, ``"package.module:Class"`` or ``"dir/file.py:Class"``
    (a user's task, e.g. ``--env examples/puck.py:Puck``), and registers it under ``path`` itself,
    so that a run's config.json names it the same way in any later process."""
    where, attr = _split_path(path)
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
            except Exception as err:  # the file's own error, said as such (Ctrl-C and exits pass through)
                del sys.modules[key]
                raise ValueError(
                    f"task file {file} raised {type(err).__name__} while importing: {err}; fix the file "
                    f"(python {where} shows where)"
                ) from err
            except BaseException:
                del sys.modules[key]
                raise
    else:
        try:
            module = importlib.import_module(where)
        except ModuleNotFoundError as err:
            raise ValueError(
                f"task {path!r}: cannot import {where!r} ({err}); put its directory on PYTHONPATH, or give the "
                f"file's path ({_PATH_EXAMPLE})"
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
    return cls


def get_class(name: str) -> Callable[..., Env]:
    """The class registered under ``name`` (or the Gymnasium id of one, :func:`canonical`), a
    task path's imported on first use (:class:`UntrustedTask` for one read from a file and not
    trusted, :func:`trust`); raises ``ValueError`` if unknown."""
    name = canonical(name)
    if name not in _REGISTRY:  # a path, of the right form
        require_trusted(name)
        return _import_path(name)
    entry = _REGISTRY[name]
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


#: What the physics options take (their constructor defaults are ``None``: the task's own).
_PHYSICS_KINDS: dict[str, type] = {"solver": str, "iterations": int, "ls_iterations": int, "cone": str, "threads": int}


def _option_kinds(cls: type) -> dict[str, tuple[type, Any]]:
    """``{option: (kind, default)}`` for the options whose values must be of one kind: ``bool``
    (True or False), ``float`` (a number; the default is an int or float), ``int`` (a whole
    number) or ``str``; a physics option's default is ``None``."""
    kinds: dict[str, tuple[type, Any]] = {}
    for p in inspect.signature(cls.__init__).parameters.values():
        d = p.default
        if d is inspect.Parameter.empty:
            continue
        if isinstance(d, bool):
            kinds[p.name] = (bool, d)
        elif isinstance(d, (int, float)):
            kinds[p.name] = (float, d)
        elif isinstance(d, str):
            kinds[p.name] = (str, d)
    for name in getattr(cls, "physics_options", ()):
        kinds.setdefault(name, (_PHYSICS_KINDS[name], None))
    return kinds


def check_options(name: str, overrides: Mapping[str, Any]) -> None:
    """Raises ``ValueError`` listing the valid options if ``overrides`` names an unknown one, and
    naming the option where a value is not of its kind (a word for a number, a number for a word)."""
    valid = options(name)
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        hint = " (choose the physics with backend=..., --backend on the command line)" if "backend" in unknown else ""
        raise ValueError(f"task {name!r} has no option {', '.join(unknown)}{hint}; its options are: {', '.join(valid)}")
    kinds = _option_kinds(get_class(name))
    for option, value in overrides.items():
        if option not in kinds:
            continue
        kind, default = kinds[option]
        if kind is str:
            ok, what = isinstance(value, str), "a word"
        elif kind is bool:  # a word such as 'False' would be truthy in the task's constructor
            ok, what = isinstance(value, bool), "True or False"
        else:
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            ok = number and (kind is float or float(value).is_integer())
            what = "a number" if kind is float else "a whole number"
        if not ok:
            was = f" (default {default!r})" if default is not None else ""
            raise ValueError(f"task {name!r} takes {what} for option {option}{was}, not {value!r}")


def is_mujoco(name: str) -> bool:
    """Whether task ``name`` is simulated by MuJoCo (and so has a physics backend)."""
    return hasattr(get_class(name), "physics_options")


def make(name: str, backend: str = "mjx", **overrides: Any) -> Env:
    """Builds the task ``name`` on physics ``backend`` with constructor ``overrides``.

    ``backend`` is ``"mjx"`` (MuJoCo's JAX port: any device, GPUs included),
    ``"native"`` (MuJoCo's C engine through ``mujoco.batch``: the fast one on a
    CPU, and Gymnasium's physics exactly) or ``"auto"`` (:func:`resolve_backend`); pure-JAX tasks (``pointmass``) are the
    same on both. A task path is imported here unless it was read from a file and not
    trusted since (:class:`UntrustedTask`, :func:`trust`). Raises ``ValueError`` for an unknown backend, naming the task's
    valid options for an unknown override, listing the tasks for an unknown name, and saying what
    to change in a task whose definition cannot work (:meth:`Env.check_definition`, run here).
    """
    backend = resolve_backend(backend)[0]
    check_options(name, overrides)
    cls = get_class(name)
    task = cls(backend=backend, **overrides) if is_mujoco(name) else cls(**overrides)
    task.check_definition()
    return task


__all__ = [
    "Env",
    "State",
    "UntrustedTask",
    "BACKENDS",
    "BACKEND_CHOICES",
    "PHYSICS_OPTIONS",
    "check_backend",
    "check_options",
    "distrust",
    "get_class",
    "is_mujoco",
    "is_path",
    "is_trusted",
    "make",
    "names",
    "options",
    "register",
    "require_trusted",
    "resolve_backend",
    "trust",
    "wrap_for_eval",
    "wrap_for_training",
]
