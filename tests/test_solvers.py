"""Every exact solver against the LQ closed form, against ipopt, and against Bellman."""

import numpy as np
import pytest
from harness.solvers import SolverError, get_solver

from harness.problems import get_problem
from tests.conftest import sample_points

SOLVERS = ["ipopt", "bonmin", "fatrop", "sqpmethod"]


@pytest.fixture(scope="module")
def lq_solvers(lq):
    return {name: get_solver(name, lq) for name in SOLVERS}


@pytest.fixture(scope="module")
def vehicle_solvers(vehicle):
    """One solve per call (the backends compared, not the multistart of :mod:`harness.solvers.starts`)."""
    return {name: get_solver(name, vehicle, starts=None) for name in SOLVERS}


@pytest.mark.parametrize("name", SOLVERS)
def test_matches_lq_closed_form(name, lq, lq_solvers):
    x0, ref = sample_points(lq, 3, seed=1)
    for n in range(1, 16):
        exact = lq.optimal_controls(x0, ref, n)
        for i in range(3):
            sol = lq_solvers[name].solve(x0[i], ref[i], n)
            assert sol.success, sol.status
            np.testing.assert_allclose(sol.u, exact[i], atol=1e-7, rtol=0)
            assert sol.cost == pytest.approx(float(lq.cost(x0[i], exact[i], ref[i, :n])), rel=1e-9)


@pytest.mark.parametrize("name", [s for s in SOLVERS if s != "ipopt"])
def test_agrees_with_ipopt_on_vehicle(name, vehicle, vehicle_solvers):
    x0, ref = sample_points(vehicle, 4, seed=2)
    for n in (1, 3, 5, 8, 12, 15):
        for i in range(4):
            ref_sol = vehicle_solvers["ipopt"].solve(x0[i], ref[i], n)
            sol = vehicle_solvers[name].solve(x0[i], ref[i], n)
            assert sol.success and ref_sol.success
            np.testing.assert_allclose(sol.u, ref_sol.u, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", SOLVERS)
def test_principle_of_optimality(name, vehicle, vehicle_solvers):
    """Re-solving the tail from x_i with r_{i+1..N} reproduces u_i of the full solution."""
    solver = vehicle_solvers[name]
    x0, ref = sample_points(vehicle, 2, seed=4)
    n = 10
    for k in range(2):
        full = solver.solve(x0[k], ref[k], n)
        for i in (1, 4, 8):
            tail = solver.solve(full.x[i], ref[k, i:n], n - i)
            np.testing.assert_allclose(tail.u[0], full.u[i], atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", SOLVERS)
def test_controls_stay_in_bounds(name, vehicle, vehicle_solvers):
    """Large offsets saturate the steering; the returned controls never leave [-0.2, 0.2]."""
    x0 = np.array([1.5, 0.15, 0.5, 0.3])
    sol = vehicle_solvers[name].solve(x0, -2 * np.ones(15), 15)
    assert sol.success
    assert np.all(np.abs(sol.u) <= 0.2)
    assert np.isclose(np.abs(sol.u).max(), 0.2)  # the bound is active here
    # ipopt and bonmin run with bound_relax_factor=0, fatrop within bounds narrowed by its own
    # widening; sqpmethod may step ~1e-8 outside, which is clipped and reported.
    assert sol.bound_violation < (1e-7 if name == "sqpmethod" else 1e-12)


def test_bonmin_prints_nothing(vehicle, capfd):
    get_solver("bonmin", vehicle).solve(np.zeros(4), np.ones(5), 5)
    out, err = capfd.readouterr()
    assert out == "" and "NLP0014I" not in err


def test_failed_solve_is_reported_as_failed(vehicle):
    sol = get_solver("ipopt", vehicle, {"max_iter": "1"}).solve(
        np.array([1.5, 0.1, 0.4, 0.3]), -np.ones(15), 15
    )
    assert not sol.success
    assert sol.status == "Maximum_Iterations_Exceeded"


def test_warm_start_saves_iterations(vehicle, vehicle_solvers):
    x0, ref = sample_points(vehicle, 1, seed=5)
    cold = vehicle_solvers["ipopt"].solve(x0[0], ref[0], 15)
    warm = vehicle_solvers["ipopt"].solve(x0[0], ref[0], 15, warm=cold)
    np.testing.assert_allclose(warm.u, cold.u, atol=1e-8)
    assert warm.iterations < cold.iterations


def test_options_are_checked_and_applied(vehicle):
    with pytest.raises(SolverError, match="No such IPOPT option: foo"):
        get_solver("ipopt", vehicle, {"foo": "1"})
    with pytest.raises(
        SolverError, match="unknown solver 'snopt'; available: acados, acados-rti, bonmin, fatrop, ipopt"
    ):
        get_solver("snopt", vehicle)
    with pytest.raises(SolverError, match="Fatrop option not supported: foo"):
        get_solver("fatrop", vehicle, {"foo": "1"})
    assert get_solver("ipopt", vehicle, {"tol": "1e-6"}).options["ipopt.tol"] == 1e-6


@pytest.mark.parametrize("problem", ["vehicle", "lq"])
def test_solver_rollout_is_the_problems(problem, request):
    """Solutions store the model rollout; the solver's CasADi evaluation must equal numpy's."""
    pb = request.getfixturevalue(problem)
    solver = get_solver("ipopt", pb)
    x0, ref = sample_points(pb, 3, seed=6)
    rng = np.random.default_rng(6)
    for i in range(3):
        u = rng.uniform(-0.2, 0.2, size=(15, 1))
        np.testing.assert_allclose(solver.rollout(x0[i], u), pb.rollout(x0[i], u), atol=1e-12, rtol=0)
        sol = solver.solve(x0[i], ref[i], 15)
        np.testing.assert_allclose(sol.x, pb.rollout(x0[i], sol.u), atol=1e-12, rtol=0)
        assert sol.cost == pytest.approx(float(pb.cost(x0[i], sol.u, ref[i])), rel=1e-12)


def test_a_problems_solver_defaults_apply_and_the_users_options_win():
    chain = get_problem("chain")
    assert get_solver("sqpmethod", chain).options["convexify_strategy"] == "none"
    mine = get_solver("sqpmethod", chain, {"convexify_strategy": "regularize"})
    assert mine.options["convexify_strategy"] == "regularize"
    assert get_solver("sqpmethod", get_problem("vehicle")).options["convexify_strategy"] == "eigen-reflect"
