"""Package attributes that load their module on first use (PEP 562).

The packages whose modules import numba or torch (``sysid.simulate``, ``sensing.sensors``, ...)
re-export their public names through :func:`lazy_attributes`, so that importing the package, or a
light module inside it, compiles nothing and loads no heavy library.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_attributes"]


def lazy_attributes(package: str, where: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """Module-level ``__getattr__`` and ``__dir__`` for a package that re-exports names lazily.

    Parameters
    ----------
    package
        The package's ``__name__`` (for the error message).
    where
        Public name -> the dotted module that defines it.

    Returns
    -------
    (__getattr__, __dir__)
        Assign both at the package's top level.
    """

    def __getattr__(name: str) -> Any:
        if name in where:
            return getattr(importlib.import_module(where[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(importlib.import_module(package).__dict__) | set(where))

    return __getattr__, __dir__
