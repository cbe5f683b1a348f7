"""What the commands share: a module callable as the API function of its name, flag
parsing (``--flag``/``--no-flag`` booleans), and the persistent compilation cache."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import types
import typing
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


def make_callable(module_name: str, fn: Callable[..., Any]) -> None:
    """Makes ``sys.modules[module_name]`` callable as ``fn``.

    ``ppo_jax.train`` and ``ppo_jax.evaluate`` are both modules (for
    ``python -m``) and API functions. Importing a submodule rebinds the
    package attribute to the module, so the module itself must be callable.
    """

    class CallableModule(types.ModuleType):
        __call__ = staticmethod(fn)

    sys.modules[module_name].__class__ = CallableModule


def parse_command(args_class: type[T], argv: Sequence[str] | None) -> T:
    """The arguments of a ``python -m ppo_jax.NAME`` command (``evaluate``, ``export``,
    ``plot``) from ``argv`` (default ``sys.argv[1:]``): flags spelled as the fields are,
    positional arguments required."""
    import tyro

    return tyro.cli(
        args_class,
        args=bool_flags(args_class, sys.argv[1:] if argv is None else argv),
        description=BOOL_HELP if args_class.__doc__ is None else f"{args_class.__doc__}\n\n{BOOL_HELP}",
        config=(tyro.conf.FlagConversionOff, tyro.conf.PositionalRequiredArgs),
    )


#: What ``--help`` says of the boolean flags (see :func:`bool_flags`).
BOOL_HELP = "A boolean flag is given as --FLAG or --no-FLAG (--FLAG True and --FLAG False work too)."


def _is_bool(hint: Any) -> bool:
    """``bool``, or ``bool | None`` (a setting whose default is an algorithm's)."""
    return hint is bool or (
        typing.get_origin(hint) in (typing.Union, types.UnionType) and bool in typing.get_args(hint)
    )


def bool_flags(args_class: type, argv: Sequence[str]) -> list[str]:
    """``argv`` with the boolean fields of ``args_class`` (a dataclass) as the parser takes
    them: ``--flag`` means ``--flag True`` and ``--no-flag`` means ``--flag False``, as
    argparse's ``store_true`` and tyro's own flags read; ``--flag True|False`` stays."""
    hints = typing.get_type_hints(args_class)
    flags = {"--" + f.name.replace("_", "-") for f in dataclasses.fields(args_class) if _is_bool(hints[f.name])}
    flags |= {flag.replace("-", "_").replace("__", "--", 1) for flag in flags}  # --anneal_lr as well
    out: list[str] = []
    for i, arg in enumerate(argv):
        following = argv[i + 1] if i + 1 < len(argv) else ""
        if arg in flags:
            out.append(arg)
            if following.lower() not in ("true", "false"):
                out.append("True")
        elif arg.startswith("--no-") and "--" + arg[5:] in flags:
            out += ["--" + arg[5:], "False"]
        elif out and out[-1] in flags and arg.lower() in ("true", "false"):
            out.append(arg.capitalize())
        else:
            out.append(arg)
    return out


def flag_value(argv: Sequence[str], flag: str) -> str | None:
    """The value given to ``flag`` (``--flag V`` or ``--flag=V``), last one wins."""
    value = None
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(flag + "="):
            value = arg.split("=", 1)[1]
    return value


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, at ``$PPO_JAX_CACHE`` or ``~/.cache/ppo_jax/xla``."""
    import jax

    path = os.environ.get("PPO_JAX_CACHE", str(Path.home() / ".cache" / "ppo_jax" / "xla"))
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@contextlib.contextmanager
def plain_warnings() -> Iterator[None]:
    """Inside, a warning (a damaged checkpoint skipped, a cut ``metrics.csv`` row) is printed as
    one ``warning: ...`` line on stderr, as the commands print their errors, not with the
    source line Python's default shows."""

    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
        print(f"warning: {message}", file=sys.stderr, flush=True)

    with warnings.catch_warnings():
        warnings.simplefilter("default")
        warnings.showwarning = show
        yield
