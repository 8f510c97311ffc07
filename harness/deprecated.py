"""Old import names kept working for a deprecation period: ``solvers`` and ``policies`` are
``harness.solvers`` and ``harness.policies``.

:func:`alias` makes the old name the very same module objects (one registry, one class per name,
never a second copy), submodules included, and warns once per name.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import ModuleType

#: the old top-level names and the modules they now are
RENAMED = {"solvers": "harness.solvers", "policies": "harness.policies"}
#: the release that removes the old names
REMOVED_IN = "0.3"


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``old.x`` as the module ``new.x`` (imported under its own name, then shared)."""

    def __init__(self, old: str, new: str) -> None:
        self.old, self.new = old, new

    def find_spec(self, fullname: str, path: object = None, target: object = None):  # noqa: ANN201
        if not fullname.startswith(self.old + "."):
            return None
        target = importlib.util.find_spec(self.new + fullname[len(self.old) :])
        return None if target is None else importlib.machinery.ModuleSpec(fullname, self, is_package=False)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        module = importlib.import_module(self.new + spec.name[len(self.old) :])
        self._spec = module.__spec__  # the import system writes the alias spec over it: restored below
        return module

    def exec_module(self, module: ModuleType) -> None:
        module.__spec__ = self._spec


def alias(old: str, new: str) -> ModuleType:
    """Make ``old`` (and every ``old.x``) the module ``new`` (``new.x``), with a DeprecationWarning."""
    warnings.warn(
        f"the import name {old!r} is deprecated: import {new!r} instead ({old!r} goes in {REMOVED_IN})",
        DeprecationWarning,
        stacklevel=3,
    )
    module = importlib.import_module(new)
    sys.modules[old] = module
    if not any(isinstance(f, _Alias) and f.old == old for f in sys.meta_path):
        sys.meta_path.insert(0, _Alias(old, new))
    return module
