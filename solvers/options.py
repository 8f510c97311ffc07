"""Solver option values as text (``--solver-option KEY=VALUE``) parsed into Python values.

Apart from any backend, so that code which only records or compares option specs (the
dataset manifest) parses them exactly as the solvers do without importing a solver.
"""

from __future__ import annotations

from typing import Any


def parse_option_value(text: str) -> Any:
    """``"1e-10"`` -> 1e-10, ``"50"`` -> 50, ``"true"`` -> True, anything else stays text."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text
