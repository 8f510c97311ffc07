"""The dynamics and cost are written once; numpy, CasADi and torch must agree on them."""

import casadi
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from harness.ops import numpy_ops, torch_ops
from harness.problems import ProblemError, get_problem

finite = st.floats(-1.0, 1.0, allow_nan=False)
states = arrays(np.float64, 4, elements=finite)
controls = arrays(np.float64, 1, elements=st.floats(-0.3, 0.3, allow_nan=False))


@pytest.mark.parametrize("name", ["vehicle", "lq"])
@settings(max_examples=200, deadline=None)
@given(x=states, u=controls, r=st.floats(-2, 2))
def test_backends_agree(name, x, u, r):
    pb = get_problem(name)
    x = x * np.array([1.5, 0.3, 1.0, 0.6])  # covers tire saturation too
    ref = np.array([r])
    x_np = pb.step(x, u, numpy_ops)
    x_ca = np.asarray(pb.casadi_step(x, u)).ravel()
    tops = torch_ops()
    x_t = pb.step(torch.tensor(x), torch.tensor(u), tops).numpy()
    np.testing.assert_allclose(x_ca, x_np, rtol=0, atol=1e-12)
    np.testing.assert_allclose(x_t, x_np, rtol=0, atol=1e-12)
    l_np = pb.utility(x_np, ref, u, numpy_ops)
    l_ca = float(pb.casadi_utility(x_np, ref, u))
    l_t = float(pb.utility(torch.tensor(x_np), torch.tensor(ref), torch.tensor(u), tops))
    assert abs(l_ca - l_np) <= 1e-12 and abs(l_t - l_np) <= 1e-12


def test_batched_numpy_matches_single(vehicle):
    rng = np.random.default_rng(3)
    x = rng.normal(size=(7, 4)) * 0.3
    u = rng.uniform(-0.2, 0.2, size=(7, 1))
    batched = vehicle.step(x, u, numpy_ops)
    for i in range(7):
        np.testing.assert_array_equal(batched[i], vehicle.step(x[i], u[i], numpy_ops))


def test_positive_steering_gives_positive_lateral_force(vehicle):
    f_front, f_rear = vehicle.tire_forces(np.zeros(4), np.array([0.05]), numpy_ops)
    assert f_front > 0 and f_rear == 0
    x1 = vehicle.step(np.zeros(4), np.array([0.05]), numpy_ops)
    assert x1[2] > 0 and x1[3] > 0  # lateral velocity and yaw rate turn left


def test_fiala_saturates_continuously(vehicle):
    p = vehicle.params
    fz = p.b / (p.a + p.b) * p.mass * p.g
    slide = np.arctan(3 * p.mu * fz / p.Cf)
    # steering past the sliding angle: force stays at mu*Fz, and is continuous there
    forces = [
        vehicle.tire_forces(np.zeros(4), np.array([d]), numpy_ops)[0]
        for d in (slide - 1e-9, slide + 1e-9, 1.0)
    ]
    np.testing.assert_allclose(forces, p.mu * fz, rtol=1e-6)


def test_paper_parameters(vehicle):
    p = vehicle.params
    assert (p.vx, p.mass, p.a, p.b, p.Iz, p.mu, p.Cf, p.Cr, p.dt) == (
        16,
        1500,
        1.14,
        1.40,
        2420,
        1,
        88000,
        94000,
        0.05,
    )
    assert vehicle.u_max.tolist() == [0.2]


def test_utility_is_the_papers(vehicle):
    x = np.array([1.0, 0.1, 0.2, 0.3])
    assert vehicle.utility(x, np.array([0.5]), np.array([0.1]), numpy_ops) == pytest.approx(
        0.25 + 10 * 0.01 + 0.09
    )


def test_parameter_overrides_and_errors():
    plant = get_problem("vehicle:mass=1650,mu=0.8")
    assert plant.params.mass == 1650 and plant.params.mu == 0.8
    assert get_problem(plant.spec).params == plant.params
    with pytest.raises(ProblemError, match="unknown parameter"):
        get_problem("vehicle:weight=3")
    with pytest.raises(ProblemError, match="available: .*lq, .*vehicle"):
        get_problem("boat")
    with pytest.raises(ProblemError, match="key=value"):
        get_problem("vehicle:mass")


def test_lq_is_the_linearised_vehicle(vehicle, lq):
    """Near the origin the nonlinear vehicle and its linearisation agree to first order."""
    x = casadi.SX.sym("x", 4)
    u = casadi.SX.sym("u", 1)
    f = vehicle.casadi_step(x, u)
    a = np.asarray(casadi.Function("a", [x, u], [casadi.jacobian(f, x)])(np.zeros(4), 0))
    b = np.asarray(casadi.Function("b", [x, u], [casadi.jacobian(f, u)])(np.zeros(4), 0))
    a_lq, b_lq = lq.matrices
    np.testing.assert_allclose(a_lq, a, atol=1e-12)
    np.testing.assert_allclose(b_lq, b, atol=1e-12)


def test_check_point_rejects_bad_input(vehicle):
    with pytest.raises(ProblemError, match="x0 needs 4"):
        vehicle.check_point([1, 2], [0] * 5, 5)
    with pytest.raises(ProblemError, match="finite"):
        vehicle.check_point([1, 2, np.inf, 0], [0] * 5, 5)
    with pytest.raises(ProblemError, match="horizon 5 needs 5"):
        vehicle.check_point([0, 0, 0, 0], [0] * 3, 5)
