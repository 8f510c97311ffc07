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

acados (:mod:`harness.solvers.acados`) is timed the same way: its generated solver's own call
(``AcadosOcpSolver.solve``, through :class:`harness.solvers.acados._Compiled`), the point and the start
set into it beforehand (untimed, a pytest-benchmark setup per round). Rows:

- ``acados`` cold and warm (kind ``solver``): converged SQP, checked against ipopt's optimum;
- ``acados-rti`` warm (kind ``rti``, not ``solver``: one real-time iteration is no exact
  solve, so it must not become "the fastest exact solver"): one SQP-RTI step from the shifted
  solution; its QP must succeed, and its distance from the optimum is recorded
  (``extra_info["max_du_from_optimum"]``);
Every backend (the CasADi plugins and acados alike) also has two rows around its core call:

- ``wrapper``: the backend's whole Python ``Solver.solve`` (checks, setting the point, the
  call, reading back, rollout and cost), not the certificate ``get_solver`` attaches. Its
  median minus the core row's is the Python-call overhead;
- ``wall``: the whole ``get_solver(...).solve``, certificate included: what a caller waits for.

Success by the certificate: every row records in ``extra_info["certified_rate"]`` the share of
its timed problems whose ``get_solver(...).solve`` solution (the same problem from the same
start) is certified optimal; the RTI rows record instead the share whose QP succeeded
(``qp_success_rate``) and the distance from the optimum (``max_du_from_optimum``). Worst case
and the 99th percentile of the per-call time come from the raw timings (``harness bench``
keeps them as ``stats["p99"]`` and ``stats["max"]``).
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from harness.solvers import Solution, get_solver, solver_status
from harness.timing.benchmarks.conftest import HORIZONS, POINTS

SOLVERS = ("ipopt", "bonmin", "fatrop", "sqpmethod")
STARTS = ("cold", "warm")


#: A timed solve must reach the optimum: its controls within this of ipopt's (at tol 1e-10).
U_TOL = 1e-6


def closed_loop_step(ipopt, x0: np.ndarray, ref: np.ndarray, horizon: int) -> list[tuple]:
    """The problems one closed-loop step in: ``(x1, r_2..r_{N+1}, shifted warm start, ipopt's
    optimum)`` per point (``ref`` covers ``horizon + 1`` steps)."""
    rows = []
    for i in range(x0.shape[0]):
        first = ipopt.solve(x0[i], ref[i], horizon)
        x1, ref1 = first.x[1], ref[i, 1 : horizon + 1]
        optimum = ipopt.solve(x1, ref1, horizon)
        assert first.success and optimum.success, f"ipopt N={horizon} point {i}"
        rows.append((x1, ref1, np.concatenate([first.u[1:], first.u[-1:]]), optimum.u))
    return rows


@pytest.fixture(scope="module")
def timed_problems(bench_problem, bench_points):
    """Per N: the problems one closed-loop step in, their warm starts and ipopt's optimum."""
    ipopt = get_solver("ipopt", bench_problem, starts=None)
    return {horizon: closed_loop_step(ipopt, *bench_points, horizon) for horizon in HORIZONS}


@pytest.fixture(scope="module")
def solver_cache(bench_problem):
    """``get(name)``: ``get_solver(name)`` (certificate attached) built once per module (building is
    not what is timed). A solver that is not available fails: CasADi's plugins come with it, acados
    with ``make``."""
    cache = {}

    def get(name):
        reason = solver_status().get(name)
        if reason is not None:
            pytest.fail(f"{name}: {reason}")
        if name not in cache:
            cache[name] = get_solver(name, bench_problem, starts=None)  # one solve per call: timed
        return cache[name]

    return get


def warm_solution(shifted: np.ndarray, n_x: int) -> Solution:
    """The shifted previous solution as a warm start (only its controls are read)."""
    return Solution(shifted, np.zeros((shifted.shape[0] + 1, n_x)), 0.0, "shifted", True, 0, 0.0)


def certified_solutions(solver, rows, horizon: int, start: str) -> list[Solution]:
    """``get_solver(...).solve`` of every timed problem from the same start (untimed)."""
    n_x = solver.problem.n_x
    return [
        solver.solve(x1, ref1, horizon, warm=None if start == "cold" else warm_solution(shifted, n_x))
        for x1, ref1, shifted, _ in rows
    ]


def certified_rate(solutions: list[Solution]) -> float:
    """The share of the timed problems whose solution is certified optimal."""
    return sum(sol.certified for sol in solutions) / len(solutions)


def solve_arguments(solver, rows, horizon: int, start: str) -> list[tuple[dict, np.ndarray]]:
    """``(nlpsol arguments, optimal controls)`` per point for one start (see the module doc)."""
    _, bounds = solver._nlp(horizon)
    out = []
    for x1, ref1, shifted, u_opt in rows:
        u_guess = shifted if start == "warm" else np.zeros_like(shifted)
        args = {
            "x0": solver.initial_guess(x1, u_guess),
            "p": np.concatenate([x1, ref1.reshape(-1)]),
            **bounds,
        }
        out.append((args, u_opt))
    return out


def core_call_errors(solver, cases, horizon: int) -> tuple[list[float], int]:
    """Per point ``max |u - u*|`` of the core ``nlpsol`` call, and how many calls flagged no success."""
    fn = solver._nlp(horizon)[0]
    errors, flagged = [], 0
    for args, u_opt in cases:
        w = np.asarray(fn(**args)["x"]).reshape(horizon, -1)
        errors.append(float(np.abs(w[:, : solver.problem.n_u] - u_opt).max()))
        flagged += not fn.stats()["success"]
    return errors, flagged


@pytest.mark.parametrize("horizon", HORIZONS, ids=lambda n: f"N{n}")
@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("solver_name", SOLVERS)
def test_exact_solve(benchmark, solver_cache, timed_problems, solver_name, start, horizon):
    solver = solver_cache(solver_name)
    fn = solver._nlp(horizon)[0]
    cases = solve_arguments(solver, timed_problems[horizon], horizon, start)
    errors, flagged = core_call_errors(solver, cases, horizon)
    # every timed call is a solve that reaches the optimum
    assert max(errors) < U_TOL, f"{solver_name} {start} N={horizon}: |u - u*| = {max(errors):.2e}"
    points = itertools.cycle([args for args, _ in cases])
    rate = certified_rate(certified_solutions(solver, timed_problems[horizon], horizon, start))
    benchmark.group = f"N={horizon}"
    benchmark.extra_info.update(
        kind="solver", backend=solver_name, start=start, N=horizon, points=POINTS,
        not_success_flagged=flagged, certified_rate=rate,
    )  # fmt: skip
    benchmark(lambda: fn(**next(points)))


# -- acados ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def acados_solver(bench_problem):
    """``get(name)``: the acados solver itself, built once per module (fails without the runtime).

    Not through ``get_solver``, whose certificate would be timed with the Python call.
    """
    cache = {}

    def get(name):
        reason = solver_status()[name]
        if reason is not None:  # make installs the runtime: its absence is a failure, not a skip
            pytest.fail(f"{name}: {reason}")
        if name not in cache:
            from harness.solvers import acados

            cache[name] = {"acados": acados.AcadosSolver, "acados-rti": acados.AcadosRtiSolver}[name](
                bench_problem, {}
            )
        return cache[name]

    return get


def acados_cases(rows, horizon: int, start: str, n_x: int) -> list[tuple]:
    """``(x1, r_2..r_{N+1}, warm Solution or None, optimal controls)`` per point."""
    return [
        (x1, ref1, warm_solution(shifted, n_x) if start == "warm" else None, u_opt)
        for x1, ref1, shifted, u_opt in rows
    ]


def acados_errors(solver, cases, horizon: int) -> tuple[list[float], int]:
    """Per point ``max |u - u*|`` of the generated solver's call from its start, and how many
    calls returned a nonzero status (SQP: not converged; RTI: a failed QP)."""
    errors, failed = [], 0
    for x1, ref1, warm, u_opt in cases:
        compiled = solver.load(x1, ref1, horizon, warm)[0]
        failed += compiled.solve() != 0
        errors.append(float(np.abs(compiled.result()[0] - u_opt).max()))
    return errors, failed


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
def test_acados_solve(benchmark, request, acados_solver, solver_cache, timed_problems, start, horizon):
    solver = acados_solver("acados")
    cases = acados_cases(timed_problems[horizon], horizon, start, solver.problem.n_x)
    errors, flagged = acados_errors(solver, cases, horizon)
    # every timed call is a solve that reaches the optimum
    assert max(errors) < U_TOL, f"acados {start} N={horizon}: |u - u*| = {max(errors):.2e}"
    rate = certified_rate(
        certified_solutions(solver_cache("acados"), timed_problems[horizon], horizon, start)
    )
    benchmark.group = f"N={horizon}"
    benchmark.extra_info.update(
        kind="solver", backend="acados", start=start, N=horizon, points=POINTS,
        not_success_flagged=flagged, certified_rate=rate,
    )  # fmt: skip
    time_generated_call(benchmark, request, solver, cases, horizon)


@pytest.mark.parametrize("horizon", HORIZONS, ids=lambda n: f"N{n}")
def test_acados_rti_step(benchmark, request, acados_solver, timed_problems, horizon):
    """One SQP-RTI iteration from the shifted solution: the share whose QP succeeded (not asserted:
    a failed QP is part of what RTI costs) and how far the step lands from the optimum."""
    solver = acados_solver("acados-rti")
    cases = acados_cases(timed_problems[horizon], horizon, "warm", solver.problem.n_x)
    du, failed = acados_errors(solver, cases, horizon)
    ok = len(cases) - failed
    assert ok > 0, f"acados-rti N={horizon}: every QP failed"
    benchmark.group = f"N={horizon}"
    benchmark.extra_info.update(
        kind="rti", backend="acados-rti", start="warm", N=horizon, points=POINTS,
        qp_success_rate=ok / len(cases), max_du_from_optimum=max(du),
        median_du_from_optimum=float(np.median(du)),
    )  # fmt: skip
    time_generated_call(benchmark, request, solver, cases, horizon)


#: (backend, start) of every wrapper and wall row: each exact solver cold and warm, RTI warm
PYTHON_CALLS = [(name, start) for name in (*SOLVERS, "acados") for start in STARTS] + [("acados-rti", "warm")]


@pytest.mark.parametrize("horizon", HORIZONS, ids=lambda n: f"N{n}")
@pytest.mark.parametrize("name, start", PYTHON_CALLS)
@pytest.mark.parametrize("layer", ["wrapper", "wall"])
def test_python_call(benchmark, solver_cache, timed_problems, layer, name, start, horizon):
    """``wrapper``: the backend's own ``Solver.solve`` (minus the core row: the Python-call
    overhead); ``wall``: ``get_solver(...).solve``, the certificate included."""
    certified = solver_cache(name)
    rows = timed_problems[horizon]
    solutions = certified_solutions(certified, rows, horizon, start)
    if name != "acados-rti":  # the same problems as the core rows: they reach the optimum
        for sol, (*_, u_opt) in zip(solutions, rows, strict=True):
            assert np.abs(sol.u - u_opt).max() < U_TOL, f"{name} {start} N={horizon} ({layer})"
    solve = certified.solve if layer == "wall" else certified.solver.solve
    cases = acados_cases(rows, horizon, start, certified.problem.n_x)
    points = itertools.cycle(cases)
    benchmark.group = f"N={horizon}"
    benchmark.extra_info.update(
        kind=layer,
        backend=name,
        start=start,
        N=horizon,
        points=POINTS,
        certified_rate=certified_rate(solutions),
    )
    if name == "acados-rti":
        benchmark.extra_info["qp_success_rate"] = sum(sol.success for sol in solutions) / len(solutions)

    def call():
        x1, ref1, warm, _ = next(points)
        return solve(x1, ref1, horizon, warm=warm)

    benchmark(call)
