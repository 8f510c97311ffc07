"""The worker's side of a build: every horizon and solver for one part's points, with one retry.

This is what runs in the worker processes, so it only solves and returns plain rows; the
client alone writes files (see :mod:`harness.dataset.build`).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from harness.parallel import cached_problem, cached_solver
from harness.problems import Problem
from solvers import Solution, Solver, SolverError
from solvers.certificate import TOLERANCES

log = logging.getLogger(__name__)


def _guess(u: np.ndarray) -> Solution:
    """A control sequence packaged as a warm start."""
    return Solution(
        u=u, x=np.empty((0,)), cost=math.nan, status="guess", success=False, iterations=0, solve_time_s=0.0
    )


def _attempt(
    solver: Solver, x0: np.ndarray, ref: np.ndarray, n: int, warm: Solution | None, pb: Problem
) -> Solution:
    """One solve; an error inside the solver becomes a failed, all-NaN solution (kept, counted)."""
    try:
        return solver.solve(x0, ref, n, warm)
    except SolverError as err:
        log.warning("solve failed: %s", err)
        nan = np.full((n, pb.n_u), math.nan)
        return Solution(nan, np.full((n + 1, pb.n_x), math.nan), math.nan, "solver_error", False, -1, 0.0)


def solve_with_retry(
    solver: Solver, pb: Problem, x0: np.ndarray, ref: np.ndarray, n: int, previous: Solution | None
) -> tuple[Solution, bool, float]:
    """Cold start; unless certified optimal, one retry from another guess (the last horizon's
    optimum, or mid-bound).

    Returns the kept solution (the retry if it was certified), whether it was retried, and the
    time spent inside both solver calls.
    """
    first = _attempt(solver, x0, ref, n, None, pb)
    if first.certified:
        return first, False, first.solve_time_s
    # three quarters up the box (exactly 0.5 u_max for symmetric bounds)
    guess = 0.5 * (pb.u_max + pb.u_min) + 0.25 * (pb.u_max - pb.u_min)
    warm = previous if previous is not None else _guess(np.tile(guess, (n, 1)))
    second = _attempt(solver, x0, ref, n, warm, pb)
    return (second if second.certified else first), True, first.solve_time_s + second.solve_time_s


def _residuals(sol: Solution) -> dict[str, float]:
    """The certificate's residuals (NaN when the solve raised and has none)."""
    if sol.certificate is None:
        return dict.fromkeys(TOLERANCES, math.nan)
    return sol.certificate.residuals()


def solve_part(task: dict[str, Any]) -> list[dict[str, Any]]:
    """Every horizon and solver for one part's points -> rows (runs in a worker)."""
    pb = cached_problem(task["problem"])  # get_problem costs ~10 ms a call
    solvers = [(name, cached_solver(task["problem"], name, opts)) for name, opts in task["solvers"]]
    rows = []
    for k, sample_id in enumerate(task["sample_id"]):
        x0, ref = np.asarray(task["x0"][k]), np.asarray(task["ref"][k])
        for name, solver in solvers:
            previous = None
            for n in task["horizons"]:
                sol, retried, seconds = solve_with_retry(solver, pb, x0, ref, n, previous)
                previous = sol if sol.certified else previous
                row = {
                    "sample_id": int(sample_id),
                    "horizon": n,
                    "solver": name,
                    "x0": x0.tolist(),
                    "ref": ref[:n].tolist(),
                    "u": sol.u.tolist(),
                    "x": sol.x.tolist(),
                    "cost": float(sol.cost),
                    "status": sol.status,
                    "success": bool(sol.success),
                    "verdict": sol.verdict,
                    **_residuals(sol),
                    "retried": retried,
                    "iterations": int(sol.iterations),
                    "solve_time_s": float(seconds),
                }
                if task["point_id"] is not None:
                    row["point_id"] = task["point_id"][k]
                rows.append(row)
    return rows
