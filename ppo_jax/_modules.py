"""Lets a command-line module double as the API function of the same name."""

from __future__ import annotations

import sys
import types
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
        args=list(sys.argv[1:] if argv is None else argv),
        config=(tyro.conf.FlagConversionOff, tyro.conf.PositionalRequiredArgs),
    )
