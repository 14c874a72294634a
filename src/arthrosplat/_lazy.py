"""Lazy package exports: a stage package names its public objects without importing them.

``arthrosplat --help`` imports every stage package (to find its ``cli`` module); importing
NumPy, OpenCV or torch there would make every call slow. A package instead declares

>>> __getattr__, __dir__ = lazy_exports(__name__, {"main": "stage"})  # doctest: +SKIP

and ``package.main`` imports ``package.stage`` on first use. An exported name must not equal
a submodule's name: importing that submodule would rebind the package attribute to the module.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from typing import Any


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """Return ``(__getattr__, __dir__)`` for ``package`` resolving ``name → package.<module>.name``."""

    def __getattr__(name: str) -> Any:
        if name not in exports:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(f"{package}.{exports[name]}"), name)

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
