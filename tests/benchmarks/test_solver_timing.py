"""Exact solvers: one N-step solve per call, for every solver, horizon and start.

What is timed is the solver's own ``nlpsol`` call with prepared arguments, not the
harness's Python wrapping around it (rollout, cost, clipping): the fairest, fastest
exact MPC a Python caller can get, so ratios against it are conservative.

The points are one closed-loop step in: the solver first solves each sampled
``(x0, r_1..r_N)``, the first control is applied, and the timed problem is the one at
``x_1`` with references ``r_2..r_{N+1}``. *cold* starts from zero controls (and their
rollout), *warm* from the previous solution shifted by one step (its last control
repeated): the start a receding-horizon controller really has. That step is taken
with ipopt for every solver, so all of them time the same problems from the same starts.

Every timed problem is first checked to reach ipopt's optimum (controls within
``U_TOL``): a fast wrong answer is not a timing. sqpmethod sometimes stops with
``Search_Direction_Becomes_Too_Small`` at the optimum; such solves count as reached and
are counted in ``extra_info["not_success_flagged"]``.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from solvers import get_solver
from tests.benchmarks.conftest import HORIZONS, POINTS

SOLVERS = ("ipopt", "bonmin", "fatrop", "sqpmethod")
STARTS = ("cold", "warm")


#: A timed solve must reach the optimum: its controls within this of ipopt's (at tol 1e-10).
U_TOL = 1e-6


@pytest.fixture(scope="module")
def timed_problems(bench_problem, bench_points):
    """Per N: the problems one closed-loop step in, their warm starts and ipopt's optimum."""
    ipopt = get_solver("ipopt", bench_problem)
    x0, ref = bench_points
    out = {}
    for horizon in HORIZONS:
        rows = []
        for i in range(x0.shape[0]):
            first = ipopt.solve(x0[i], ref[i], horizon)
            x1, ref1 = first.x[1], ref[i, 1 : horizon + 1]
            optimum = ipopt.solve(x1, ref1, horizon)
            assert first.success and optimum.success, f"ipopt N={horizon} point {i}"
            rows.append((x1, ref1, np.concatenate([first.u[1:], first.u[-1:]]), optimum.u))
        out[horizon] = rows
    return out


@pytest.fixture(scope="module")
def solver_cache(bench_problem):
    """Solvers built once per module (building is not what is timed)."""
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = get_solver(name, bench_problem)
        return cache[name]

    return get


def solve_arguments(solver, rows, horizon: int, start: str) -> list[tuple[dict, np.ndarray]]:
    """``(nlpsol arguments, optimal controls)`` per point for one start (see the module doc)."""
    _, lbw, ubw = solver._nlp(horizon)
    out = []
    for x1, ref1, shifted, u_opt in rows:
        u_guess = shifted if start == "warm" else np.zeros_like(shifted)
        args = {
            "x0": solver.initial_guess(x1, u_guess),
            "p": np.concatenate([x1, ref1.reshape(-1)]),
            "lbx": lbw,
            "ubx": ubw,
            "lbg": 0,
            "ubg": 0,
        }
        out.append((args, u_opt))
    return out


@pytest.mark.parametrize("horizon", HORIZONS, ids=lambda n: f"N{n}")
@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("solver_name", SOLVERS)
def test_exact_solve(benchmark, solver_cache, timed_problems, solver_name, start, horizon):
    solver = solver_cache(solver_name)
    fn = solver._nlp(horizon)[0]
    cases = solve_arguments(solver, timed_problems[horizon], horizon, start)
    flagged = 0
    for args, u_opt in cases:  # every timed call is a solve that reaches the optimum
        w = np.asarray(fn(**args)["x"]).reshape(horizon, -1)
        err = np.abs(w[:, : solver.problem.n_u] - u_opt).max()
        assert err < U_TOL, f"{solver_name} {start} N={horizon}: |u - u*| = {err:.2e}"
        flagged += not fn.stats()["success"]
    points = itertools.cycle([args for args, _ in cases])
    benchmark.group = f"N={horizon}"
    benchmark.extra_info.update(
        kind="solver", backend=solver_name, start=start, N=horizon, points=POINTS, not_success_flagged=flagged
    )
    benchmark(lambda: fn(**next(points)))
