"""Exact NMPC solvers behind one protocol: ``get_solver("ipopt", problem, {"tol": 1e-10})``.

Built in: the CasADi ``nlpsol`` plugins (:mod:`harness.solvers.casadi_nlp`) and acados
(:mod:`harness.solvers.acados`: ``acados``, converged SQP, and ``acados-rti``, one real-time iteration
for closed loops), whose runtime ``make`` installs and which is loaded only when such a solver
is built. :func:`solver_status` says which solvers can be used here, and why not.

Third-party solvers register a factory ``(problem, options) -> Solver`` in the
``harness.solvers`` entry point group.
"""

from __future__ import annotations

# the deprecated name 'solvers', found in a source checkout: the same modules as harness.solvers
if __name__ != "harness.solvers":
    from harness.deprecated import alias

    alias(__name__, "harness.solvers")

from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from harness.solvers.base import Solution, Solver, SolverError
from harness.solvers.casadi_nlp import PLUGIN_DEFAULTS, CasadiSolver
from harness.solvers.starts import MultistartSolver, Starts

from harness.problems import Problem

#: Solvers in :mod:`harness.solvers.acados` by registered name (imported only by their factory).
ACADOS_SOLVERS = {"acados": "AcadosSolver", "acados-rti": "AcadosRtiSolver"}


def _acados_factory(class_name: str) -> Callable[[Problem, dict[str, Any]], Solver]:
    def make(problem: Problem, options: dict[str, Any]) -> Solver:
        from harness.solvers import acados  # lazily: loading acados is for those who use it

        return getattr(acados, class_name)(problem, options)

    return make


def available_solvers() -> dict[str, Callable[[Problem, dict[str, Any]], Solver]]:
    """Every registered solver's factory (see :func:`solver_status` for which can run here)."""
    found: dict[str, Callable[[Problem, dict[str, Any]], Solver]] = {
        name: (lambda problem, options, name=name: CasadiSolver(problem, name, options))
        for name in PLUGIN_DEFAULTS
    }
    found.update({name: _acados_factory(cls) for name, cls in ACADOS_SOLVERS.items()})
    for ep in entry_points(group="harness.solvers"):
        found.setdefault(ep.name, lambda problem, options, ep=ep: ep.load()(problem, options))
    return found


def solver_status() -> dict[str, str | None]:
    """``name -> None`` for a solver that can be used here, else the reason it cannot.

    Cheap: nothing is loaded (acados' runtime is looked for on disk; plugins are trusted).
    """
    from harness.solvers.acados import runtime_status

    acados_reason = runtime_status()
    return {name: acados_reason if name in ACADOS_SOLVERS else None for name in available_solvers()}


def get_solver(
    name: str,
    problem: Problem,
    options: dict[str, Any] | None = None,
    starts: Starts | None | str = "default",
) -> Solver:
    """The solver ``name`` for ``problem``; every solution it returns carries the harness's own
    optimality certificate (:mod:`harness.solvers.certificate`), whatever the backend.

    An exact solver solves from the structured ``starts`` of :mod:`harness.solvers.starts` (``"default"``:
    :meth:`Starts.default`, every start on a problem not declared convex) and returns the best
    certified solution; ``None`` is one solve from the given start (what a timing measures).
    A real-time solver (one iteration per call) always makes one.
    """
    from harness.solvers.certificate import CertifiedSolver

    factories = available_solvers()
    if name not in factories:
        raise SolverError(f"unknown solver {name!r}; available: {', '.join(sorted(factories))}")
    certified = CertifiedSolver(factories[name](problem, dict(options or {})), problem)
    if starts == "default":
        starts = Starts.default(problem)
    if starts is None or not getattr(certified, "exact", True):
        return certified
    if not isinstance(starts, Starts):
        raise SolverError(f"starts must be a Starts, None or 'default', got {starts!r}")
    return MultistartSolver(certified, problem, starts)


__all__ = [
    "CasadiSolver",
    "Solution",
    "Solver",
    "SolverError",
    "Starts",
    "available_solvers",
    "get_solver",
    "solver_status",
]
