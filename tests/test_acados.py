"""acados: converged SQP against ipopt, bounds, warm starts, SQP-RTI in a closed loop, the
compiled-solver cache across processes, and a missing runtime reported instead of crashing;
path constraints against the double integrator's QP oracle, a terminal cost against ipopt, and
an infeasible problem reported as a status.

The solvers here use the default cache (``acados/`` under the user cache folder): one compiled
library per solver kind serves every horizon, so a cold cache costs two builds (a few seconds
each) and a warm one nothing. The cache test builds in its own temporary directory.
"""

import dataclasses
import json
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from harness.solvers import SolverError, get_solver, solver_status
from harness.solvers.acados import (
    CACHE_ENV,
    RUNTIME_ENV,
    AcadosSolver,
    load_runtime,
    runtime_status,
    solver_options,
)

from harness.cli import main
from harness.problems import ProblemError, get_problem
from harness.problems.double_integrator import DoubleIntegrator
from harness.sampling import make_sampler, parse_reference
from harness.simulation import (
    MPCController,
    closed_loop_cost,
    model_step,
    reference_values,
    shift_warm,
    simulate,
)
from tests.conftest import sample_points

ROOT = Path(__file__).resolve().parents[1]


def without_runtime(test):
    """Marks a test that needs no acados runtime: it runs, and must pass, without one."""
    test.without_runtime = True
    return test


@pytest.fixture(scope="module")
def acados_runtime():
    """The runtime ``make`` installs (into ``.venv/acados``): its absence fails, it is never a skip."""
    reason = runtime_status()
    if reason is not None:
        pytest.fail(f"{reason} (a test that needs the runtime fails without it, never skips)", pytrace=False)
    return load_runtime()


@pytest.fixture(autouse=True)
def _needs_runtime(request):
    """Every test here but the :func:`without_runtime` ones needs the runtime."""
    if not getattr(request.function, "without_runtime", False):
        request.getfixturevalue("acados_runtime")


@pytest.fixture(scope="module")
def acados(vehicle, acados_runtime):
    return get_solver("acados", vehicle, starts=None)  # the backend: one solve per call


@pytest.fixture(scope="module")
def rti(vehicle, acados_runtime):
    return get_solver("acados-rti", vehicle)


@pytest.fixture(scope="module")
def ipopt(vehicle):
    return get_solver("ipopt", vehicle)


def test_agrees_with_ipopt_for_every_horizon(vehicle, acados, ipopt):
    x0, ref = sample_points(vehicle, 3, seed=2)
    for n in range(1, 16):
        for i in range(3):
            sol, exact = acados.solve(x0[i], ref[i], n), ipopt.solve(x0[i], ref[i], n)
            assert sol.success and exact.success, (n, i, sol.status)
            assert sol.status == "success" and sol.solver == "acados" and sol.iterations >= 1
            assert abs(sol.u[0, 0] - exact.u[0, 0]) <= 1e-8, (n, i)
            np.testing.assert_allclose(sol.u, exact.u, atol=1e-8, rtol=0)
            assert sol.cost == pytest.approx(exact.cost, rel=1e-9)
            # the stored states are the model rollout of the stored controls, the cost their cost
            np.testing.assert_allclose(sol.x, vehicle.rollout(x0[i], sol.u), atol=1e-12, rtol=0)
            assert sol.cost == pytest.approx(float(vehicle.cost(x0[i], sol.u, ref[i])), rel=1e-12)
            assert sol.defect < 1e-9 and 0 < sol.solve_time_s < 1


def test_controls_stay_in_bounds(vehicle, acados):
    """Large offsets saturate the steering; the returned controls never leave [-0.2, 0.2]."""
    sol = acados.solve(np.array([1.5, 0.15, 0.5, 0.3]), -2 * np.ones(15), 15)
    assert sol.success
    assert np.all(np.abs(sol.u) <= 0.2) and np.isclose(np.abs(sol.u).max(), 0.2)  # the bound is active
    assert sol.bound_violation < 1e-10


def test_warm_start_reaches_the_same_optimum(vehicle, acados):
    x0, ref = sample_points(vehicle, 2, seed=5)
    for i in range(2):
        cold = acados.solve(x0[i], ref[i], 15)
        again = acados.solve(x0[i], ref[i], 15, warm=cold)
        shifted = acados.solve(x0[i], ref[i], 15, warm=dataclasses.replace(cold, u=cold.u[5:]))  # padded
        for warm in (again, shifted):
            assert warm.success
            np.testing.assert_allclose(warm.u, cold.u, atol=1e-9, rtol=0)
        assert again.iterations < cold.iterations
        # a solve depends on its arguments only, not on what was solved before
        assert acados.solve(x0[i], ref[i], 15).iterations == cold.iterations


def test_bad_input_and_options_are_solver_errors(vehicle, acados):
    with pytest.raises(SolverError, match="horizon must be an integer >= 1"):
        acados.solve(np.zeros(4), np.zeros(3), 0)
    with pytest.raises(ProblemError, match="x0 needs 4 values"):
        acados.solve(np.zeros(3), np.zeros(3), 3)
    with pytest.raises(SolverError, match="unknown acados option 'foo'"):
        get_solver("acados", vehicle, {"foo": "1"})
    with pytest.raises(SolverError, match="'nlp_solver_type' is set by the formulation"):
        get_solver("acados", vehicle, {"nlp_solver_type": "SQP_RTI"})
    with pytest.raises(SolverError, match="acados option qp_solver='FOO'"):
        get_solver("acados", vehicle, {"qp_solver": "FOO"})
    parsed = solver_options(
        load_runtime().template, {"tol": "1e-9", "max_iter": "50", "qp_solver_iter_max": 9}
    )
    assert parsed["tol"] == 1e-9 and parsed["nlp_solver_max_iter"] == 50 and parsed["qp_solver_iter_max"] == 9
    assert parsed["hessian_approx"] == "EXACT" and parsed["regularize_method"] == "PROJECT"


@pytest.mark.slow
def test_failed_solve_is_reported_as_failed(vehicle):
    sol = get_solver("acados", vehicle, {"max_iter": "1"}, starts=None).solve(
        np.array([1.5, 0.1, 0.4, 0.3]), -np.ones(15), 15
    )
    assert not sol.success and sol.status == "max_iter" and sol.iterations == 1
    assert np.all(np.abs(sol.u) <= 0.2) and np.isfinite(sol.cost)  # the last iterate, clipped, is kept


def test_solvers_pickle_as_what_rebuilds_them(vehicle):
    solver = AcadosSolver(vehicle, {})
    again = pickle.loads(pickle.dumps(solver))
    x0, ref = sample_points(vehicle, 1, seed=9)
    assert type(again) is AcadosSolver and again.options == solver.options
    np.testing.assert_array_equal(again.solve(x0[0], ref[0], 6).u, solver.solve(x0[0], ref[0], 6).u)


def test_rti_says_it_is_one_iteration(vehicle, acados, rti):
    assert acados.exact is True and rti.exact is False
    x0, ref = sample_points(vehicle, 1, seed=7)
    start = rti.solve(x0[0], ref[0], 15)  # no warm start: iterated from zero until converged
    assert start.status == "rti_start" and start.success and start.iterations > 1
    np.testing.assert_allclose(start.u, acados.solve(x0[0], ref[0], 15).u, atol=1e-8, rtol=0)
    # the tail from x_1 (principle of optimality): one Newton step from its optimum stays there
    tail = rti.solve(start.x[1], ref[0, 1:], 14, warm=shift_warm(start))
    assert tail.status == "rti" and tail.success and tail.iterations == 1 and tail.solver == "acados-rti"
    np.testing.assert_allclose(tail.u, start.u[1:], atol=1e-8, rtol=0)
    # a receding step (a new reference at the end): one step towards the new optimum, not onto it
    ref2 = np.concatenate([ref[0, 1:], [[-1.0]]])
    step = rti.solve(start.x[1], ref2, 15, warm=shift_warm(start))
    exact = acados.solve(start.x[1], ref2, 15)
    assert step.iterations == 1 and 1e-9 < np.abs(step.u - exact.u).max() < 1e-2
    # the multipliers go with the solution they belong to: kept for its shift, not for another start
    assert rti.multipliers(15, shift_warm(step).u) is not None
    assert rti.multipliers(15, exact.u) is None
    other = rti.solve(start.x[1], ref2, 15, warm=exact)  # from the optimum, with zero multipliers
    assert other.status == "rti" and np.abs(other.u - exact.u).max() < 1e-7


@pytest.mark.slow
def test_rti_closed_loop_is_within_one_percent_of_ipopt(vehicle, rti, ipopt):
    """N = 15, 200 steps, the sine reference, one state: L within 1% of exact MPC's."""
    horizon, steps = 15, 200
    reference, _ = parse_reference("sine:amplitude=1,period=5")
    r = reference_values(reference, vehicle.dt, steps + horizon + 1)
    x0 = make_sampler(vehicle).sample(0, range(1))[0]
    cost = {}
    for name, solver in (("ipopt", ipopt), ("acados-rti", rti)):
        mpc = MPCController(solver)
        run = simulate(mpc, model_step(vehicle), x0, r, steps, horizon)
        cost[name] = float(closed_loop_cost(vehicle, run.x, run.u, r)[0])
        assert all(s.success for s in mpc.solutions)  # RTI: every QP solved
    assert [s.status for s in mpc.solutions] == ["rti_start"] + ["rti"] * (steps - 1)
    assert abs(cost["acados-rti"] / cost["ipopt"] - 1) < 0.01, cost


def test_cli_solve_with_acados(vehicle, ipopt):
    x0 = [0.5, 0.02, -0.1, 0.05]
    args = ["--x0", ",".join(map(str, x0)), "--ref", ",".join(["0.3"] * 15), "--horizon", "1-15", "--json"]
    res = CliRunner().invoke(main, ["solve", "--solver", "acados", *args])
    assert res.exit_code == 0, res.output
    records = json.loads(res.stdout)  # nothing acados prints reaches stdout
    assert [r["horizon"] for r in records] == list(range(1, 16))
    for r in records:
        assert r["success"] and r["solver"] == "acados" and r["status"] == "success"
        exact = ipopt.solve(np.array(x0), 0.3 * np.ones(15), r["horizon"])
        assert abs(r["u"][0] - exact.u[0, 0]) <= 1e-8


@without_runtime
def test_missing_runtime_is_reported_not_a_crash(vehicle, tmp_path, monkeypatch):
    monkeypatch.setenv(RUNTIME_ENV, str(tmp_path))
    with pytest.raises(SolverError, match=f"acados runtime not found at {tmp_path}.*: run make"):
        get_solver("acados", vehicle)
    with pytest.raises(SolverError, match="acados runtime not found"):
        get_solver("acados-rti", vehicle)
    status = solver_status()
    assert status["acados"] == status["acados-rti"] == runtime_status() and "run make" in status["acados"]
    assert all(status[name] is None for name in ("ipopt", "bonmin", "fatrop", "sqpmethod"))
    res = CliRunner().invoke(main, ["solve", "--solver", "acados", "--x0", "0,0,0,0", "--ref", "1,1"])
    assert res.exit_code == 2 and "acados runtime not found" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_status_lists_acados_as_available_here():
    assert solver_status()["acados"] is None and solver_status()["acados-rti"] is None


@without_runtime
def test_importing_solvers_loads_no_acados():
    code = "import sys, harness.cli, solvers; print(sorted(m for m in sys.modules if 'acados' in m))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


_BUILD = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from harness.problems import get_problem
    from harness.solvers import get_solver

    solver = get_solver("acados", get_problem("vehicle"))
    sol = solver.solve(np.array([0.5, 0.02, -0.1, 0.05]), 0.3 * np.ones(3), 3)
    seconds, built = solver.library_time
    where = str(solver.library())
    print(json.dumps({"built": built, "seconds": seconds, "u": sol.u.ravel().tolist(), "dir": where}))
    """
)


@pytest.mark.slow
def test_compiled_solver_is_cached_across_processes(tmp_path):
    """Two processes building one key at once both succeed; a third process reuses the build."""
    env = {**os.environ, CACHE_ENV: str(tmp_path)}

    def start():
        return subprocess.Popen(
            [sys.executable, "-c", _BUILD], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )

    def result(proc):
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err.decode()
        return json.loads(out.decode().strip().splitlines()[-1])

    racers = [start(), start()]
    results = [result(p) for p in racers]
    results.append(result(start()))  # after the first two finished
    assert all(r["built"] for r in results[:2]) and not results[2]["built"]
    assert results[2]["seconds"] < 1.0
    assert len({r["dir"] for r in results}) == 1 and all(r["u"] == results[0]["u"] for r in results)
    assert [p.name for p in tmp_path.iterdir()] == [Path(results[0]["dir"]).name]  # no temp dirs left


def test_verify_closed_loop_against_rti_through_the_cli(tmp_path):
    """``--mpc-solver acados-rti``: the deployable baseline in the closed-loop check, on workers."""
    pretrained = ROOT / "policies" / "pretrained" / "vehicle-rmpc.pt"
    args = ["-q", "verify", "--policy", f"rmpc:{pretrained}", "--problem", "vehicle"]
    args += [
        "--checks",
        "closed_loop",
        "--mpc-solver",
        "acados-rti",
        "--cycles",
        "15",
        "--initial-states",
        "2",
    ]
    args += ["--steps", "60", "--workers", "2", "--out", str(tmp_path)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code in (0, 1), result.output
    report = json.loads((tmp_path / "report.json").read_text())
    row = report["checks"]["closed_loop"]["cycles"][0]
    assert report["options"]["mpc_solver"] == "acados-rti" and row["mpc_failed_solves"] == 0
    assert abs(row["ratio"] - 1) < 0.05, row  # the pretrained policy and RTI are both near exact MPC


# -- path constraints, terminal costs, infeasibility (the double integrator) ----------------------
@pytest.fixture(scope="module")
def di():
    return get_problem("double_integrator")


@pytest.fixture(scope="module")
def di_acados(di, acados_runtime):
    return get_solver("acados", di)


class TerminalDoubleIntegrator(DoubleIntegrator):
    """The double integrator with ``V_f = 10 (p_N - r_N)^2``. Named and parametrised like the
    plain one, so only its compiled functions tell the two apart (the cache key must)."""

    def terminal_cost(self, x_last, r_last, ops):
        p, _ = ops.split(x_last)
        (ref,) = ops.split(r_last)
        return 10.0 * (p - ref) ** 2


def test_path_constraints_match_the_qp_oracle_where_active(di, di_acados):
    """|v_i| <= 1 is hard: where the oracle's optimum has it active, acados' controls are the
    oracle's to 1e-7 (u0 included), certified, and its own states keep the limit."""
    x0, ref = make_sampler(di).sample(0, range(24))
    # v_1 = 0.95 + 0.1 u_0 <= 1 towards a far setpoint: stage 0's constraint (on x_1) binds u_0 = 0.5
    x0, ref = np.vstack([x0, [[0.0, 0.95]]]), np.concatenate([ref, np.full((1, 15, 1), 3.0)])
    active = 0
    for n in (5, 15):
        oracle = di.optimal_controls(x0, ref, n)
        for i in range(x0.shape[0]):
            if di.path_constraints(di.rollout(x0[i], oracle[i]), oracle[i]).max() < -1e-6:
                continue  # not active at the optimum: the box alone, tested on the vehicle
            active += 1
            sol = di_acados.solve(x0[i], ref[i], n)
            assert sol.status == "success" and sol.verdict == "optimal", (n, i, sol.status, sol.certificate)
            assert abs(sol.u[0, 0] - oracle[i, 0, 0]) <= 1e-7, (n, i)
            np.testing.assert_allclose(sol.u, oracle[i], atol=1e-7, rtol=0)
            assert di.path_constraints(sol.x, sol.u).max() <= 1e-9
            assert sol.cost == pytest.approx(float(di.cost(x0[i], oracle[i], ref[i])), rel=1e-9)
    assert active >= 10, active  # a third of the sampled points drive v onto its limit
    first = di_acados.solve(x0[-1], ref[-1], 15)
    assert first.u[0, 0] == pytest.approx(0.5, abs=1e-9) and first.x[1, 1] == pytest.approx(1.0, abs=1e-9)


def test_rti_closed_loop_keeps_the_velocity_limit(di):
    """200 steps of SQP-RTI at N = 15 on the default sine reference, whose speed exceeds v_max.

    Seen: the closed-loop states keep |v| <= 1 to 2e-12, L is ipopt's to 2e-6 (relative); the
    plans are not always feasible: at one step of 200 qpOASES' QP solution leaves the bounds and
    the velocity limit by 4.6e-5 (QP status success), so the clipped plan's rollout exceeds the
    limit by 4.2e-5 (that solution is uncertified; one RTI step is not an optimum)."""
    horizon, steps = 15, 200
    reference, _ = parse_reference(di.closed_loop_reference)
    r = reference_values(reference, di.dt, steps + horizon + 1)
    x0 = make_sampler(di).sample(0, range(1))[0]
    runs, solutions = {}, {}
    for name in ("ipopt", "acados-rti"):
        mpc = MPCController(get_solver(name, di))
        runs[name] = simulate(mpc, model_step(di), x0, r, steps, horizon)
        solutions[name] = mpc.solutions
    rti = solutions["acados-rti"]
    assert [s.status for s in rti] == ["rti_start"] + ["rti"] * (steps - 1) and all(s.success for s in rti)
    v = runs["acados-rti"].x[0, :, 1]
    assert np.sum(np.abs(v) >= 1 - 1e-6) >= 10  # the limit is active along the way
    assert np.abs(v).max() <= 1 + 1e-9
    planned = max(float(di.path_constraints(s.x, s.u).max()) for s in rti)
    assert planned <= 1e-3, planned
    cost = {name: float(closed_loop_cost(di, run.x, run.u, r)[0]) for name, run in runs.items()}
    assert abs(cost["acados-rti"] / cost["ipopt"] - 1) < 1e-4, cost


def test_terminal_cost_agrees_with_ipopt():
    """V_f on x_N with p_N = r_N: acados' controls are ipopt's to 1e-7 for N = 1..15.

    ipopt runs at tol 1e-12: at its default 1e-10 it is up to 2.9e-7 from this problem's exact
    optimum (a hand-condensed QP with the terminal cost), acados 3e-11."""
    pb, plain = TerminalDoubleIntegrator(), DoubleIntegrator()
    solver, ipopt = get_solver("acados", pb), get_solver("ipopt", pb, {"tol": 1e-12})
    without = get_solver("acados", plain)
    assert pb.spec == plain.spec and solver.cache_dir() != without.cache_dir()
    x0, ref = make_sampler(pb).sample(1, range(6))
    changed = 0.0
    for n in (1, 2, 5, 10, 15):
        for i in range(x0.shape[0]):
            sol, exact = solver.solve(x0[i], ref[i], n), ipopt.solve(x0[i], ref[i], n)
            assert sol.verdict == "optimal" and exact.verdict == "optimal", (n, i, sol.status, exact.status)
            np.testing.assert_allclose(sol.u, exact.u, atol=1e-7, rtol=0)
            assert sol.cost == pytest.approx(exact.cost, rel=1e-9)
            assert sol.cost == pytest.approx(float(pb.cost(x0[i], sol.u, ref[i])), rel=1e-12)  # V_f counted
            changed = max(changed, float(np.abs(sol.u - without.solve(x0[i], ref[i], n).u).max()))
    assert changed > 0.1  # the terminal cost changes the optimum: it is in the compiled problem


def test_infeasible_problem_is_a_status_not_an_exception(capfd):
    """|v| <= 0.1 with |u| <= 0.01 from v_0 = 0.5: v_1 >= 0.499, no control is feasible.

    Both solvers, cold and warm, report qpOASES' infeasible QP as ``qp_infeasible`` (verdict
    infeasible), keep their clipped start, and print nothing (acados' own failure message
    would otherwise land on stdout, in ``harness solve --json``'s output)."""
    bad = get_problem("double_integrator:u_max=0.01,v_max=0.1")
    x0, ref = np.array([0.0, 0.5]), np.zeros((15, 1))
    capfd.readouterr()
    for name, status in (("acados", "qp_infeasible"), ("acados-rti", "rti_start_qp_infeasible")):
        solver = get_solver(name, bad)
        cold = solver.solve(x0, ref, 15)
        warm = solver.solve(x0, ref, 15, warm=cold)  # RTI: the one-iteration path
        warm_status = "rti_qp_infeasible" if name == "acados-rti" else status
        for sol, expected in ((cold, status), (warm, warm_status)):
            assert sol.status == expected and not sol.success, (name, sol.status)
            assert sol.verdict == "infeasible", (name, sol.certificate)
            assert sol.certificate.primal_infeasibility >= 0.3  # v_1 - v_max >= 0.399
            assert np.all(np.abs(sol.u) <= 0.01) and np.isfinite(sol.cost)
    assert capfd.readouterr().out == ""


@pytest.mark.slow
def test_infeasible_problem_with_hpipm_is_a_failure(capfd):
    """HPIPM has no infeasibility detection: the same problem is a ``qp_failure``, solver_failed."""
    bad = get_problem("double_integrator:u_max=0.01,v_max=0.1")
    capfd.readouterr()
    sol = get_solver("acados", bad, {"qp_solver": "PARTIAL_CONDENSING_HPIPM"}).solve(
        np.array([0.0, 0.5]), np.zeros((15, 1)), 15
    )
    assert sol.status == "qp_failure" and not sol.success and sol.verdict == "solver_failed"
    assert capfd.readouterr().out == ""


@without_runtime
def test_a_missing_runtime_fails_the_tests_that_need_it_and_skips_none(tmp_path):
    """Planted defect: this module run with the runtime looked for in an empty folder. The tests that
    need it fail (an error at setup, with the reason), those that do not still pass, none is skipped."""
    need, need_not = "test_status_lists_acados_as_available_here", "test_importing_solvers_loads_no_acados"
    env = {**os.environ, RUNTIME_ENV: str(tmp_path / "no-acados")}
    done = subprocess.run(
        [sys.executable, "-m", "pytest", __file__, "-p", "no:cacheprovider", "-q", "-rA",
         "--benchmark-disable", "-k", f"{need} or {need_not} or agrees_with_ipopt"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    out = done.stdout
    assert done.returncode == 1, out[-3000:]
    assert f"PASSED tests/test_acados.py::{need_not}" in out, out[-3000:]
    for test in (need, "test_agrees_with_ipopt_for_every_horizon"):  # through the autouse, a fixture
        assert f"ERROR tests/test_acados.py::{test}" in out, out[-3000:]
    assert "acados runtime not found" in out and "never skips" in out
    assert "skipped" not in out.splitlines()[-1], out.splitlines()[-1]
