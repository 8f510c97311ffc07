"""The worker's side of a build: every horizon and solver for one part's points, from structured starts.

This is what runs in the worker processes, so it only solves and returns plain rows; the
client alone writes files (see :mod:`harness.dataset.build`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np

from harness.parallel import cached_problem, cached_solver
from harness.problems import Problem
from harness.solvers import Solution, Solver, SolverError
from harness.solvers.certificate import TOLERANCES
from harness.solvers.starts import guess, horizon_inconsistencies

log = logging.getLogger(__name__)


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


def _cost(sol: Solution) -> float:
    return float(sol.cost) if sol.certified else math.nan


def solve_point(solver: Solver, pb: Problem, x0: np.ndarray, ref: np.ndarray, horizons: list[int]) -> dict:
    """Every horizon of one point: each solved from its structured starts with the previous
    horizon's optimum first, then re-solved from any neighbouring horizon's solution that beats it
    (:func:`harness.solvers.starts.horizon_inconsistencies`) until none does or none of those re-solves
    improves. Returns ``N -> Solution`` (its ``search`` counts every start tried)."""
    sols: dict[int, Solution] = {}
    previous = None
    for n in horizons:
        sols[n] = _attempt(solver, x0, ref, n, previous, pb)
        previous = sols[n] if sols[n].certified else previous
    polish = getattr(solver, "solver", solver)  # one solve from the given start
    for _ in horizons:
        found = horizon_inconsistencies(
            pb,
            x0[None],
            ref[None],
            {n: s.u[None] for n, s in sols.items()},
            {n: [_cost(s)] for n, s in sols.items()},
        )
        improved = False
        for inc in found:
            old = sols[inc.horizon]
            new = _attempt(polish, x0, ref, inc.horizon, guess(inc.u), pb)
            won = new.certified and new.cost < old.cost
            search = old.search.improved(f"N={inc.source}", new.cost if won else None) if old.search else None
            kept = new if won else old
            sols[inc.horizon] = dataclasses.replace(
                kept, search=search, solve_time_s=old.solve_time_s + new.solve_time_s
            )
            improved |= won
        if not improved:
            break
    return sols


def _inconsistent(pb: Problem, x0: np.ndarray, ref: np.ndarray, sols: dict[int, Solution]) -> list:
    """The point's labels a neighbouring horizon's solution beats."""
    u = {n: s.u[None] for n, s in sols.items()}
    return horizon_inconsistencies(
        pb, x0[None], ref[None], u, {n: np.array([_cost(s)]) for n, s in sols.items()}
    )


def _search(sol: Solution) -> dict[str, Any]:
    """How the row was found: starts tried, the winning one and its gap over the first start."""
    if sol.search is None:
        return {"starts": 1, "start": "cold", "start_gap": 0.0 if sol.certified else math.nan}
    return sol.search.as_dict()


def _residuals(sol: Solution) -> dict[str, float]:
    """The certificate's residuals (NaN when the solve raised and has none)."""
    if sol.certificate is None:
        return dict.fromkeys(TOLERANCES, math.nan)
    return sol.certificate.residuals()


def solve_part(task: dict[str, Any]) -> list[dict[str, Any]]:
    """Every horizon and solver for one part's points -> rows (runs in a worker)."""
    pb = cached_problem(task["problem"])  # get_problem costs ~10 ms a call
    solvers = [
        (name, cached_solver(task["problem"], name, opts, task["starts"])) for name, opts in task["solvers"]
    ]
    rows = []
    for k, sample_id in enumerate(task["sample_id"]):
        x0, ref = np.asarray(task["x0"][k]), np.asarray(task["ref"][k])
        for name, solver in solvers:
            sols = solve_point(solver, pb, x0, ref, task["horizons"])
            local = {inc.horizon for inc in _inconsistent(pb, x0, ref, sols)}
            for n, sol in sols.items():
                found = _search(sol)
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
                    # the first start was not certified, and others were tried
                    "retried": found["starts"] > 1 and not math.isfinite(found["start_gap"]),
                    **found,
                    "local_optimum": n in local,
                    "iterations": int(sol.iterations),
                    "solve_time_s": float(sol.solve_time_s),
                }
                if task["point_id"] is not None:
                    row["point_id"] = task["point_id"][k]
                rows.append(row)
    return rows
