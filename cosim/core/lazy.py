"""Lazy re-exports for the sub-packages' ``__init__``: ``cosim.core.run_system`` imports
``cosim.core.master`` on first use only, so importing a sub-package stays cheap (the CLI, the
HIL adapter's bundle) and no ``__init__`` takes part in an import circle."""

from __future__ import annotations

from importlib import import_module
from typing import Any, Callable, Mapping


def lazy_exports(package: str, exports: Mapping[str, str]) -> tuple[list[str], Callable[[str], Any]]:
    """``(__all__, __getattr__)`` for ``package``: ``exports`` maps a public name to the submodule
    (relative to the package) that defines it."""

    def getattr_(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(import_module(f"{package}.{module}"), name)

    return sorted(exports), getattr_
