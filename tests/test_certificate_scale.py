"""The certificate's primal infeasibility is judged on each quantity's own scale: a bound's
overshoot over ``max(1, |bound|)``, a state's defect over ``max(1, |x|)``, a path constraint
over ``max(1, its declared scale)``. Each test plants the excursion in a solver's raw iterate
(or in the problem's constraint) and checks the verdict on both sides of the tolerance."""

import numpy as np
import pytest
from harness.solvers import available_solvers, get_solver
from harness.solvers.casadi_nlp import CasadiSolver
from harness.solvers.certificate import TOLERANCES, CertifiedSolver, Certifier

from harness.problems import ProblemError, get_problem
from harness.problems.double_integrator import DoubleIntegrator
from harness.sampling import make_sampler

TOL = TOLERANCES["primal_infeasibility"]


def backend(name, problem):
    """The bare backend (no structured starts): one solve, whose raw iterate a test can plant."""
    return available_solvers()[name](problem, {})


def plant(monkeypatch, solver, horizon, u_raw, x_raw):
    """The backend's next solve at ``horizon`` ends at the raw iterate ``(u_raw, x_raw)``."""
    if isinstance(solver, CasadiSolver):
        nlp = solver._buffered[horizon]
        monkeypatch.setattr(nlp, "solve", lambda **_: np.hstack([u_raw, x_raw[1:]]).reshape(-1))
    else:  # acados: the solve runs, its result is replaced
        compiled = solver._compiled(horizon)
        real = compiled.result
        monkeypatch.setattr(compiled, "result", lambda: (u_raw.copy(), x_raw.copy(), real()[2]))


def planted_certificate(monkeypatch, name, problem, x0, ref, horizon, du=0.0, dx=0.0):
    """ipopt's certified solution, returned by ``name`` with ``du`` added to its raw controls and
    ``dx`` to its raw states: the certificate the harness then gives."""
    exact = CertifiedSolver(backend("ipopt", problem), problem).solve(x0, ref, horizon)
    assert exact.certified, exact.certificate  # positive control: the point itself is an optimum
    solver = backend(name, problem)
    solver.solve(x0, ref, horizon, exact)  # builds the horizon's solver
    plant(monkeypatch, solver, horizon, exact.u + du, exact.x + dx)
    sol = CertifiedSolver(solver, problem).solve(x0, ref, horizon, exact)
    np.testing.assert_allclose(sol.u, exact.u, rtol=0, atol=1e-9)  # an overshoot is clipped back
    return exact, sol.certificate


#: a falling-away start 2 m off the set-point (the cart-pole's force saturates), a start 6 m
#: behind a double integrator's reference (its acceleration saturates)
CARTPOLE = np.array([-1.0, -0.4, -1.0, -1.0]), np.full((20, 1), 1.0), 20
DOUBLE_INTEGRATOR = np.array([-3.0, 0.0]), np.full((15, 1), 3.0), 15


@pytest.mark.parametrize(
    ("spec", "overshoot", "certified"),
    [
        ("cartpole", 8e-7, True),  # 1e-8 of 80 N: fatrop's own bound relaxation
        ("cartpole", 1e-5, False),  # 1.25e-7 of 80 N
        ("double_integrator", 8e-7, False),  # 8e-7 of 1
        ("double_integrator:u_max=0.01", 8e-7, False),  # 8e-5 of 0.01
        ("double_integrator:u_max=0.01", 5e-8, True),  # below 1 the scale is 1 (max(1, |bound|))
    ],
)
@pytest.mark.parametrize("name", ["ipopt", "acados"])
def test_a_bound_overshoot_is_judged_relative_to_the_bound(monkeypatch, name, spec, overshoot, certified):
    problem = get_problem(spec)
    x0, ref, horizon = CARTPOLE if spec == "cartpole" else DOUBLE_INTEGRATOR
    exact = CertifiedSolver(backend("ipopt", problem), problem).solve(x0, ref, horizon)
    bound = float(problem.u_max[0])
    at_upper, at_lower = exact.u >= bound * (1 - 1e-9), exact.u <= -bound * (1 - 1e-9)
    assert (at_upper | at_lower).any()  # the overshoot lands on an active bound
    raw = np.where(at_upper, bound + overshoot, np.where(at_lower, -bound - overshoot, exact.u))
    du = raw - exact.u
    _, cert = planted_certificate(monkeypatch, name, problem, x0, ref, horizon, du=du)
    assert cert.primal_infeasibility == pytest.approx(overshoot / max(1.0, bound), rel=1e-6)
    assert cert.certified == certified, cert


@pytest.mark.parametrize("name", ["ipopt", "acados"])
def test_a_state_defect_is_judged_relative_to_the_state(monkeypatch, name):
    """The CSTR's temperatures are ~130 degC, its concentrations below 1 mol/l: the same 5e-6
    off the rollout is 4e-8 of a temperature and 5e-6 (scale 1) of a concentration."""
    cstr = get_problem("cstr")
    x0, ref = make_sampler(cstr, None, 5).sample(0, range(1))
    verdicts = {}
    for state in ("C_b", "T_R"):
        dx = np.zeros((6, cstr.n_x))
        dx[3, cstr.state_names.index(state)] = 5e-6
        exact, cert = planted_certificate(monkeypatch, name, cstr, x0[0], ref[0], 5, dx=dx)
        expected = 5e-6 / max(1.0, abs(exact.x[3, cstr.state_names.index(state)]))
        assert cert.primal_infeasibility == pytest.approx(expected, rel=1e-6)
        verdicts[state] = cert.certified
    assert verdicts == {"C_b": False, "T_R": True}


@pytest.mark.parametrize(
    ("params", "overshoot", "certified"),
    [
        ({"u_max": 100.0, "v_max": 20.0}, 8e-7, True),  # 4e-8 of 20 m/s
        ({"u_max": 100.0, "v_max": 20.0}, 1e-5, False),  # 5e-7 of 20 m/s
        ({"u_max": 1.0, "v_max": 1.0}, 8e-7, False),  # 8e-7 of 1 m/s
        ({"u_max": 1.0, "v_max": 0.01}, 2e-7, False),  # 2e-5 of 0.01 m/s, above 1e-7 absolute
    ],
)
def test_a_path_constraint_overshoot_is_judged_relative_to_its_scale(params, overshoot, certified):
    """The optimum with ``|v| <= v_max`` active, certified against ``v_max - overshoot``: the same
    controls then break the speed limit by ``overshoot``."""
    problem = get_problem("double_integrator").with_params(**params)
    x0, ref, horizon = np.array([-3.0, 0.0]), np.full((15, 1), 30.0), 15
    exact = CertifiedSolver(backend("ipopt", problem), problem).solve(x0, ref, horizon)
    assert exact.certified and np.max(np.abs(exact.x[:, 1])) == pytest.approx(params["v_max"], rel=1e-9)
    tighter = problem.with_params(v_max=params["v_max"] - overshoot)
    cert = Certifier(tighter).certify(x0, ref, exact.u, True, exact.status)
    assert cert.primal_infeasibility == pytest.approx(overshoot / max(1.0, params["v_max"]), rel=1e-3)
    assert cert.certified == certified, cert


@pytest.mark.parametrize("spec", ["cartpole", "cartpole:F_max=0.5"])
def test_fatrop_stays_inside_the_problems_own_bounds(spec):
    """fatrop widens every bound by 1e-8 max(1, |bound|) and has no option against it; the NLP
    it gets is narrowed by as much, so its iterate needs no clipping (which, re-rolled through the
    unstable pendulum, would leave the returned controls short of stationarity)."""
    cartpole = get_problem(spec)
    x0, ref = make_sampler(cartpole, None, 20).sample(0, range(4))
    fatrop = CertifiedSolver(backend("fatrop", cartpole), cartpole)
    saturated = 0
    for i in range(4):
        sol = fatrop.solve(x0[i], ref[i], 20)
        saturated += np.any(np.abs(sol.u) >= cartpole.u_max[0] * (1 - 1e-9))
        assert sol.bound_violation <= 1e-15 and sol.certified, (sol.bound_violation, sol.certificate)
    assert saturated  # some bound was active


def test_fatrop_meets_the_path_constraints_without_widening():
    """The double integrator's speed limit: fatrop's h is <= 0 to rounding, not to its 1e-8."""
    problem = get_problem("double_integrator")
    x0, ref = make_sampler(problem, None, 15).sample(0, range(8))
    fatrop = CertifiedSolver(backend("fatrop", problem), problem)
    worst = []
    for i in range(8):
        sol = fatrop.solve(x0[i], ref[i], 15)
        assert sol.certified, sol.certificate
        worst.append(np.max(problem.path_constraints(sol.x, sol.u)))
    assert -1e-9 < max(worst) <= 1e-12, worst  # active somewhere, never broken


@pytest.mark.parametrize(
    ("scale", "message"),
    [([np.nan, 1.0], "constraint_scale must be finite"), ([1.0], r"constraint_scale must have shape \(2,\)")],
)
def test_a_constraint_scale_that_is_no_scale_is_refused(scale, message):
    class Declared(DoubleIntegrator):
        constraint_scale = np.array(scale)

    with pytest.raises(ProblemError, match=message):
        Declared().validate()


@pytest.mark.parametrize("free", ["both", "lower"])
def test_an_unbounded_control_is_certified_in_its_own_unit(free):
    """An infinite bound is no active bound: the optimum of an unbounded input is certified (the
    range used to scale its gradient would be inf, and inf * 0 is NaN, never certified)."""
    import warnings

    vehicle = get_problem("vehicle")

    class Free(type(vehicle)):
        name = "free"
        u_max = property(lambda self: np.array([np.inf]) if free == "both" else np.array([0.2]))
        u_min = property(lambda self: np.array([-np.inf]))

    pb = Free()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no 'invalid value' from the residuals either
        sol = get_solver("ipopt", pb).solve(np.array([0.5, 0.02, -0.1, 0.05]), np.full((3, 1), 0.3), 3)
    assert sol.certified and np.isfinite(sol.certificate.stationarity)
