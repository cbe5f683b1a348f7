"""Lets a command-line module double as the API function of the same name."""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from collections.abc import Callable, Sequence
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
    return hint is bool or (typing.get_origin(hint) in (typing.Union, types.UnionType) and bool in typing.get_args(hint))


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
