"""Public names of a package imported on first use (PEP 562 module `__getattr__`).

`import stagejax` imports JAX and sets its float64 mode, nothing more: the solver, the transcriptions,
diffrax and the rest are imported when a name that needs them is first used. A program that reads its
command line first (the `stagejax` command) can so start loading stored executables while the rest of
the package is still being imported (stagejax/_executables.py, `preload`).
"""

from __future__ import annotations

import importlib
import sys


def exports(package: str, table: dict[str, tuple[str, ...]]):
    """`(__all__, __getattr__, __dir__)` for `package`, whose public names are `table`'s: for each
    submodule (relative to the package), the names it defines."""
    where = {name: module for module, names in table.items() for name in names}

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module, package), name)
        setattr(sys.modules[package], name, value)  # later lookups find it directly
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(where))

    return sorted(where), __getattr__, __dir__
