"""Lets a command-line module double as the API function of the same name."""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from typing import Any


def make_callable(module_name: str, fn: Callable[..., Any]) -> None:
    """Makes ``sys.modules[module_name]`` callable as ``fn``.

    ``ppo_jax.train`` and ``ppo_jax.evaluate`` are both modules (for
    ``python -m``) and API functions. Importing a submodule rebinds the
    package attribute to the module, so the module itself must be callable.
    """

    class CallableModule(types.ModuleType):
        __call__ = staticmethod(fn)

    sys.modules[module_name].__class__ = CallableModule
