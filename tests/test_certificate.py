"""Optimality certificates judge the point, not the status word: true optima pass whatever the
solver said, a perturbed "success" is caught, and bounds are handled with their multipliers."""

import dataclasses

import numpy as np
import pytest
from harness.solvers import get_solver
from harness.solvers.certificate import ACTIVE, TOLERANCES, CertifiedSolver, Certifier, verdict

from harness.sampling import make_sampler


@pytest.fixture(scope="module")
def points(vehicle):
    return make_sampler(vehicle, n_ref=15).sample(1000, range(24))


@pytest.mark.parametrize("name", ["ipopt", "fatrop", "sqpmethod", "bonmin"])
def test_every_backend_is_certified_on_the_lq_oracle(lq, name):
    solver = CertifiedSolver(get_solver(name, lq), lq)
    x0, ref = make_sampler(lq, n_ref=8).sample(3, range(4))
    for k in range(4):
        for n in (1, 4, 8):
            sol = solver.solve(x0[k], ref[k], n)
            assert sol.verdict == "optimal", (sol.status, sol.certificate)
            np.testing.assert_allclose(
                sol.u, lq.optimal_controls(x0[k : k + 1], ref[k : k + 1], n)[0], atol=1e-6
            )


def test_a_false_failure_is_certified_optimal(vehicle, points):
    """sqpmethod reports Search_Direction_Becomes_Too_Small at sample 11, N = 9 and 11 (CasADi 3.8)."""
    x0, ref = points
    sqp = CertifiedSolver(get_solver("sqpmethod", vehicle), vehicle)
    ipopt = get_solver("ipopt", vehicle)
    statuses = []
    for n in (9, 11):
        sol = sqp.solve(x0[11], ref[11], n)
        statuses.append(sol.status)
        assert sol.verdict == "optimal" and sol.certified
        assert np.max(np.abs(sol.u - ipopt.solve(x0[11], ref[11], n).u)) < 1e-8
    assert not all(s == "Solve_Succeeded" for s in statuses), "no false failure left to certify"


def test_a_perturbed_success_is_uncertified(vehicle, points):
    x0, ref = points
    sol = get_solver("ipopt", vehicle).solve(x0[0], ref[0], 10)
    cert = Certifier(vehicle)
    assert cert.certify(x0[0], ref[0], sol.u, True, sol.status).verdict == "optimal"
    wrong = np.clip(sol.u + 1e-3, vehicle.u_min, vehicle.u_max)
    forged = cert.certify(x0[0], ref[0], wrong, True, "Solve_Succeeded")
    assert forged.verdict == "uncertified" and forged.stationarity > TOLERANCES["stationarity"]
    assert cert.certify(x0[0], ref[0], wrong, False, "Maximum_Iterations_Exceeded").verdict == "solver_failed"
    nan = cert.certify(x0[0], ref[0], np.full_like(sol.u, np.nan), False, "solver_error")
    assert nan.verdict == "solver_failed" and np.isnan(nan.stationarity)


def test_active_bounds_need_the_right_multiplier_sign(lq):
    """A large reference saturates the controls: the optimum sits on a bound and is certified;
    pinning an interior optimum to a bound is not."""
    cert = Certifier(lq)
    x0, ref = np.zeros(4), np.full((6, 1), 1000.0)
    sol = get_solver("ipopt", lq).solve(x0, ref, 6)
    at_bound = np.isclose(np.abs(sol.u), lq.u_max)
    assert at_bound.any() and cert.certify(x0, ref, sol.u, True, sol.status).certified
    small = np.full((6, 1), 0.1)
    interior = get_solver("ipopt", lq).solve(x0, small, 6).u
    assert np.all(np.abs(interior) < 0.9 * lq.u_max)
    pinned = interior.copy()
    pinned[0] = lq.u_max
    assert not cert.certify(x0, small, pinned, True, "Solve_Succeeded").certified


def test_a_bound_approached_from_inside_is_judged_by_complementarity(lq):
    """An optimum on a bound, moved inside it: within ACTIVE of the range (where an interior-point
    solver stops, mu / multiplier short) the first-order cost gap, multiplier x distance, decides;
    farther inside the pull toward the bound is a stationarity residual."""
    cert = Certifier(lq)
    x0, ref = np.zeros(4), np.full((6, 1), 1000.0)
    sol = get_solver("ipopt", lq).solve(x0, ref, 6)
    on_bound = np.isclose(np.abs(sol.u), lq.u_max)
    span = lq.u_max - lq.u_min

    def moved(share):
        return sol.u - np.sign(sol.u) * share * span * on_bound

    near = cert.residuals(x0, ref, moved(0.2 * ACTIVE))
    assert 0 < near["complementarity"] <= TOLERANCES["complementarity"]
    assert cert.certify(x0, ref, moved(0.2 * ACTIVE), True, "Solve_Succeeded").certified
    far = cert.residuals(x0, ref, moved(50 * ACTIVE))
    assert far["stationarity"] > TOLERANCES["stationarity"]
    assert not cert.certify(x0, ref, moved(50 * ACTIVE), True, "Solve_Succeeded").certified


def test_verdict_taxonomy():
    good = dict.fromkeys(TOLERANCES, 0.0)
    bad = {**good, "stationarity": 1.0}
    assert verdict(good, False, "Maximum_Iterations_Exceeded") == "optimal"
    assert verdict(bad, True, "Solve_Succeeded") == "uncertified"
    assert verdict(bad, False, "Infeasible_Problem_Detected") == "infeasible"
    assert verdict(bad, False, "Maximum_Iterations_Exceeded") == "solver_failed"


def test_solution_keeps_the_solvers_word_next_to_the_verdict(lq):
    sol = CertifiedSolver(get_solver("ipopt", lq), lq).solve(np.zeros(4), np.zeros((2, 1)), 2)
    record = sol.as_dict()
    assert record["success"] and record["verdict"] == "optimal" and set(TOLERANCES) <= set(record)
    assert dataclasses.replace(sol, certificate=None).verdict == "uncertified"
