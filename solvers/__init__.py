"""Exact NMPC solvers behind one protocol: ``get_solver("ipopt", problem, {"tol": 1e-10})``.

Third-party solvers register a factory ``(problem, options) -> Solver`` in the
``harness.solvers`` entry point group.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from harness.problems import Problem
from solvers.base import Solution, Solver, SolverError
from solvers.casadi_nlp import PLUGIN_DEFAULTS, CasadiSolver


def available_solvers() -> dict[str, Callable[[Problem, dict[str, Any]], Solver]]:
    found: dict[str, Callable[[Problem, dict[str, Any]], Solver]] = {
        name: (lambda problem, options, name=name: CasadiSolver(problem, name, options))
        for name in PLUGIN_DEFAULTS
    }
    for ep in entry_points(group="harness.solvers"):
        found.setdefault(ep.name, lambda problem, options, ep=ep: ep.load()(problem, options))
    return found


def get_solver(name: str, problem: Problem, options: dict[str, Any] | None = None) -> Solver:
    factories = available_solvers()
    if name not in factories:
        raise SolverError(f"unknown solver {name!r}; available: {', '.join(sorted(factories))}")
    return factories[name](problem, dict(options or {}))


__all__ = ["CasadiSolver", "Solution", "Solver", "SolverError", "available_solvers", "get_solver"]
