"""Solver-comparison and verification harness for learned (recurrent) MPC.

Python entry points (imported lazily): ``harness.get_problem``, ``harness.load_dataset``,
``harness.load_policy``, ``harness.build_dataset`` and ``harness.verify``.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "get_problem": "harness.problems:get_problem",
    "load_dataset": "harness.dataset:load_dataset",
    "load_policy": "harness.policies:load_policy",
    "build_dataset": "harness.dataset:build_dataset",
    "verify": "harness.verification:verify",
}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'harness' has no attribute {name!r}")
    module, _, attr = _LAZY[name].partition(":")
    return getattr(importlib.import_module(module), attr)


__all__ = list(_LAZY)
