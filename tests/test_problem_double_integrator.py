"""The state-constrained double integrator against its convex-QP oracle, and the certificate with
path constraints and a terminal cost."""

import numpy as np
import pytest
from harness.solvers import get_solver
from harness.solvers.certificate import TOLERANCES, Certifier

from harness.problems import DoubleIntegrator, get_problem
from harness.sampling import make_sampler

HORIZON = 15


@pytest.fixture(scope="module")
def di():
    return get_problem("double_integrator")


@pytest.fixture(scope="module")
def points(di):
    return make_sampler(di, None, n_ref=HORIZON).sample(0, range(12))


def velocity_active(di, x0, u) -> np.ndarray:
    """Whether the rollout of ``u`` reaches the velocity limit (within 1e-6)."""
    return np.max(di.path_constraints(di.rollout(x0, u), u), axis=(-2, -1)) > -1e-6


def test_the_oracle_is_the_problems_own_cost(di, points):
    """The hand-written QP matrices give the cost that ``step`` and ``utility`` give."""
    x0, ref = points
    m = di.qp(HORIZON)
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, size=(len(x0), HORIZON))
    z = np.hstack([x0, ref[..., 0]])
    const = di.cost(x0, np.zeros((len(x0), HORIZON, 1)), ref)
    quad = 0.5 * np.einsum("bi,ij,bj->b", u, m["H"], u) + np.einsum("bi,ij,bj->b", u, m["G"], z) + const
    assert np.allclose(quad, di.cost(x0, u[..., None], ref), rtol=1e-12, atol=1e-9)
    v = np.einsum("ij,bj->bi", m["A"], u) + np.einsum("ij,bj->bi", m["E"], z)
    assert np.allclose(v, di.rollout(x0, u[..., None])[:, 1:, 1], atol=1e-12)


def test_the_velocity_limit_is_active_on_a_fifth_of_200_samples(di):
    x0, ref = make_sampler(di, None, n_ref=HORIZON).sample(0, range(200))
    u = di.optimal_controls(x0, ref, HORIZON)
    share = velocity_active(di, x0, u).mean()
    assert share >= 0.2, share
    assert np.max(di.path_constraints(di.rollout(x0, u), u)) <= 1e-9  # the oracle is feasible


@pytest.mark.parametrize("name", ["ipopt", "fatrop", "sqpmethod"])
def test_exact_solvers_agree_with_the_qp_oracle(di, points, name):
    x0, ref = points
    oracle = di.optimal_controls(x0, ref, HORIZON)
    assert velocity_active(di, x0, oracle).any(), "no point with the constraint active"
    solver = get_solver(name, di)
    for i in range(len(x0)):
        sol = solver.solve(x0[i], ref[i], HORIZON)
        assert sol.verdict == "optimal", (i, sol.status, sol.certificate)
        assert abs(sol.u[0, 0] - oracle[i, 0, 0]) <= 1e-7, (i, sol.u[0, 0], oracle[i, 0, 0])


def test_a_point_that_breaks_the_path_constraint_is_not_certified(di, points):
    x0, ref = points
    cert = Certifier(di)
    full = np.ones((HORIZON, 1))  # full throttle from v0 > 0 breaks |v| <= 1
    start = np.array([0.0, 0.9])
    res = cert.residuals(start, ref[0], full)
    assert res["primal_infeasibility"] > 0.5
    assert not cert.certify(start, ref[0], full, True, "Solve_Succeeded").certified


def test_a_move_along_an_active_constraint_is_uncertified(di, points):
    """On an optimum with v at its limit, a perturbation that stays feasible loses stationarity."""
    x0, ref = points
    oracle = di.optimal_controls(x0, ref, HORIZON)
    h = np.max(di.path_constraints(di.rollout(x0, oracle), oracle), axis=-2)  # (points, side)
    side = np.where(h[:, 0] >= h[:, 1], 1.0, -1.0)  # +1: at +v_max, -1: at -v_max
    # a point at its limit whose first control can move away from it (not at its own bound)
    movable = velocity_active(di, x0, oracle) & (side * oracle[:, 0, 0] > -1 + 1e-3)
    i = int(np.flatnonzero(movable)[0])
    cert = Certifier(di)
    assert cert.certify(x0[i], ref[i], oracle[i], True, "ok").certified
    moved = oracle[i].copy()
    moved[0] -= 1e-3 * side[i]  # slower towards the limit at first: still feasible, not optimal
    res = cert.residuals(x0[i], ref[i], np.clip(moved, -1, 1))
    assert res["primal_infeasibility"] == 0.0 or res["primal_infeasibility"] < 1e-7
    assert res["stationarity"] > TOLERANCES["stationarity"], res


class TerminalDI(DoubleIntegrator):
    """The double integrator with ``V_f = 10 (p_N - r_N)^2``."""

    name = "terminal_di"

    def terminal_cost(self, x_last, r_last, ops):
        p, _ = ops.split(x_last)
        (r,) = ops.split(r_last)
        return 10.0 * (p - r) ** 2


def test_a_terminal_cost_enters_the_cost_the_solvers_and_the_certificate():
    pb = TerminalDI()
    assert pb.has_terminal_cost and not get_problem("double_integrator").has_terminal_cost
    x0, ref = np.array([1.0, 0.0]), np.full((5, 1), -1.0)
    u = np.zeros((5, 1))
    plain = get_problem("double_integrator").cost(x0, u, ref)
    assert pb.cost(x0, u, ref) == pytest.approx(plain + 10.0 * (1.0 - -1.0) ** 2)
    sols = [get_solver(name, pb).solve(x0, ref, 5) for name in ("ipopt", "sqpmethod")]
    assert all(s.verdict == "optimal" for s in sols)
    assert abs(sols[0].u[0, 0] - sols[1].u[0, 0]) <= 1e-7
    assert sols[0].cost == pytest.approx(pb.cost(x0, sols[0].u, ref), rel=1e-12)
    no_terminal = get_solver("ipopt", get_problem("double_integrator")).solve(x0, ref, 5)
    assert abs(no_terminal.u[-1, 0] - sols[0].u[-1, 0]) > 1e-3  # the terminal cost changed the plan


def test_an_infeasible_exact_problem_is_a_verdict_and_counted(tmp_path):
    """Too fast for the velocity limit with too little thrust: ipopt says infeasible, the
    certificate agrees (the point breaks the constraint), and the dataset counts it."""
    from harness.dataset import build_dataset

    spec = "double_integrator:u_max=0.01,v_max=0.1"
    sol = get_solver("ipopt", get_problem(spec)).solve(np.array([0.0, 0.5]), np.zeros((3, 1)), 3)
    assert sol.verdict == "infeasible" and sol.certificate.primal_infeasibility > 0.1
    points = tmp_path / "points.jsonl"
    points.write_text('{"x0": [0, 0.5], "ref": [0, 0, 0]}\n{"x0": [0, 0.05], "ref": [0, 0, 0]}\n')
    summary = build_dataset(
        tmp_path / "d", problem=spec, points=points, horizons=[3], workers=1, progress=False
    )
    assert summary["rows"] == 2
    assert [(k, n) for k, n in summary["failures"]["ipopt"].items()] == [
        ("infeasible (Infeasible_Problem_Detected)", 1)
    ], summary["failures"]
