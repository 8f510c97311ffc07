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

acados (:mod:`solvers.acados`) is timed the same way: its generated solver's own call
(``AcadosOcpSolver.solve``, through :class:`solvers.acados._Compiled`), the point and the start
set into it beforehand (untimed, a pytest-benchmark setup per round). Rows:

- ``acados`` cold and warm (kind ``solver``): converged SQP, checked against ipopt's optimum;
- ``acados-rti`` warm (kind ``rti``, not ``solver``: one real-time iteration is no exact
  solve, so it must not become "the fastest exact solver"): one SQP-RTI step from the shifted
  solution; its QP must succeed, and its distance from the optimum is recorded
  (``extra_info["max_du_from_optimum"]``);
- the whole Python ``Solver.solve`` of each (kind ``wrapper``): checks, setting the point,
  the call, reading back, rollout and cost (not the certificate ``get_solver`` attaches).
  Its median minus the row above is the Python-call overhead.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from solvers import Solution, get_solver, solver_status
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


# -- acados ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def acados_solver(bench_problem):
    """``get(name)``: the acados solver itself, built once per module (skipped without the runtime).

    Not through ``get_solver``, whose certificate would be timed with the Python call.
    """
    cache = {}

    def get(name):
        reason = solver_status()[name]
        if reason is not None:
            pytest.skip(reason)
        if name not in cache:
            from solvers import acados

            cache[name] = {"acados": acados.AcadosSolver, "acados-rti": acados.AcadosRtiSolver}[name](
                bench_problem, {}
            )
        return cache[name]

    return get


def acados_cases(rows, horizon: int, start: str, n_x: int) -> list[tuple]:
    """``(x1, r_2..r_{N+1}, warm Solution or None, optimal controls)`` per point."""
    out = []
    for x1, ref1, shifted, u_opt in rows:
        warm = None
        if start == "warm":
            warm = Solution(shifted, np.zeros((horizon + 1, n_x)), 0.0, "shifted", True, 0, 0.0)
        out.append((x1, ref1, warm, u_opt))
    return out


def pedantic_rounds(request, seconds_per_call: float) -> int:
    """As many rounds as the run's --benchmark-max-time allows, at least --benchmark-min-rounds."""
    max_time = float(request.config.getoption("benchmark_max_time"))
    min_rounds = int(request.config.getoption("benchmark_min_rounds"))
    return max(min_rounds, min(20_000, int(max_time / max(seconds_per_call, 1e-6))))


def time_generated_call(benchmark, request, solver, cases, horizon: int) -> None:
    """Time the generated solver's call alone; each round first loads the next point (untimed)."""
    points = itertools.cycle(cases)
    compiled = solver.load(cases[0][0], cases[0][1], horizon, cases[0][2])[0]

    def setup():
        x1, ref1, warm, _ = next(points)
        solver.load(x1, ref1, horizon, warm)

    setup()
    begin = time.perf_counter()
    compiled.solve()
    per_call = time.perf_counter() - begin
    benchmark.pedantic(
        compiled.solve, setup=setup, rounds=pedantic_rounds(request, per_call), warmup_rounds=1, iterations=1
    )


@pytest.mark.parametrize("horizon", HORIZONS, ids=lambda n: f"N{n}")
@pytest.mark.parametrize("start", STARTS)
def test_acados_solve(benchmark, request, acados_solver, timed_problems, start, horizon):
    solver = acados_solver("acados")
    cases = acados_cases(timed_problems[horizon], horizon, start, solver.problem.n_x)
    flagged = 0
    for x1, ref1, warm, u_opt in cases:  # every timed call is a solve that reaches the optimum
        compiled = solver.load(x1, ref1, horizon, warm)[0]
        flagged += compiled.solve() != 0
        err = np.abs(compiled.result()[0] - u_opt).max()
        assert err < U_TOL, f"acados {start} N={horizon}: |u - u*| = {err:.2e}"
    benchmark.group = f"N={horizon}"
    benchmark.extra_info.update(
        kind="solver", backend="acados", start=start, N=horizon, points=POINTS, not_success_flagged=flagged
    )
    time_generated_call(benchmark, request, solver, cases, horizon)


@pytest.mark.parametrize("horizon", HORIZONS, ids=lambda n: f"N{n}")
def test_acados_rti_step(benchmark, request, acados_solver, timed_problems, horizon):
    solver = acados_solver("acados-rti")
    cases = acados_cases(timed_problems[horizon], horizon, "warm", solver.problem.n_x)
    du = 0.0
    for x1, ref1, warm, u_opt in cases:
        compiled = solver.load(x1, ref1, horizon, warm)[0]
        assert compiled.solve() == 0, f"acados-rti N={horizon}: the QP failed"
        du = max(du, float(np.abs(compiled.result()[0] - u_opt).max()))
    benchmark.group = f"N={horizon}"
    benchmark.extra_info.update(
        kind="rti", backend="acados-rti", start="warm", N=horizon, points=POINTS, max_du_from_optimum=du
    )
    time_generated_call(benchmark, request, solver, cases, horizon)


@pytest.mark.parametrize("horizon", HORIZONS, ids=lambda n: f"N{n}")
@pytest.mark.parametrize("name, start", [("acados", "cold"), ("acados", "warm"), ("acados-rti", "warm")])
def test_acados_python_call(benchmark, acados_solver, timed_problems, name, start, horizon):
    """The whole ``Solver.solve``: with the row above, the Python-call overhead."""
    solver = acados_solver(name)
    cases = acados_cases(timed_problems[horizon], horizon, start, solver.problem.n_x)
    points = itertools.cycle(cases)
    benchmark.group = f"N={horizon}"
    benchmark.extra_info.update(kind="wrapper", backend=name, start=start, N=horizon, points=POINTS)

    def call():
        x1, ref1, warm, _ = next(points)
        return solver.solve(x1, ref1, horizon, warm=warm)

    sol = benchmark(call)
    assert sol.success
