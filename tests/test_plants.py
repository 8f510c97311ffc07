"""Plants for closed-loop runs: specs, parameter mismatch and the RK4 integration of derivative()."""

import numpy as np
import pytest
import scipy.linalg

from harness.ops import numpy_ops
from harness.plants import PlantError, default_plants, parse_plant


def test_model_plant_is_the_problem_step(vehicle):
    x, u = np.array([[0.5, 0.02, -0.1, 0.05]]), np.array([[0.1]])
    plant = parse_plant("model", vehicle)
    assert np.array_equal(plant.step(x, u), vehicle.step(x, u, numpy_ops))


def test_perturbed_plant_changes_parameters_not_the_model(vehicle):
    plant = parse_plant("vehicle:mass=1650,mu=0.8", vehicle)
    assert plant.dynamics.params.mass == 1650 and plant.dynamics.params.mu == 0.8
    assert vehicle.params.mass == 1500
    x, u = np.array([[0.5, 0.02, -0.1, 0.05]]), np.array([[0.15]])
    assert not np.allclose(plant.step(x, u), vehicle.step(x, u, numpy_ops))


def test_rk4_is_fourth_order_and_differs_from_euler(vehicle):
    x, u = np.array([[0.5, 0.1, -0.4, 0.3]]), np.array([[0.2]])
    fine = parse_plant("rk4:substeps=200", vehicle).step(x, u)
    err = {k: np.max(np.abs(parse_plant(f"rk4:substeps={k}", vehicle).step(x, u) - fine)) for k in (2, 4)}
    assert 10 < err[2] / err[4] < 22  # 2^4 = 16
    assert np.max(np.abs(vehicle.step(x, u, numpy_ops) - fine)) > 100 * err[2]


def test_rk4_with_parameter_overrides(vehicle):
    plant = parse_plant("rk4:substeps=5,mu=0.8", vehicle)
    assert plant.substeps == 5 and plant.dynamics.params.mu == 0.8


@pytest.mark.parametrize(
    "spec, message",
    [
        ("bicycle", "unknown plant"),
        ("lq:mass=1650", "unknown plant"),
        ("vehicle:mass=heavy", "must be numbers"),
        ("vehicle:colour=1", "unknown parameter"),
        ("rk4:substeps=0", "substeps must be >= 1"),
        ("rk4:substeps=two", "substeps must be an integer"),
        ("vehicle:mass", "expected key=value"),
    ],
)
def test_bad_plant_specs_are_refused(vehicle, spec, message):
    with pytest.raises(PlantError, match=message):
        parse_plant(spec, vehicle)


def test_rk4_needs_a_continuous_time_model():
    from examples.double_integrator import DoubleIntegrator  # defines only the discrete step

    with pytest.raises(PlantError, match="no continuous-time model"):
        parse_plant("rk4", DoubleIntegrator())


def test_lq_rk4_plant_integrates_the_linear_model(lq):
    """RK4 of dx/dt = A_c x + B_c u with many substeps is the matrix exponential."""
    plant = parse_plant("rk4:substeps=50", lq)
    a_c, b_c = lq.continuous_matrices
    m = scipy.linalg.expm(np.block([[a_c, b_c], [np.zeros((1, 5))]]) * lq.dt)
    x, u = np.array([0.5, 0.05, -0.2, 0.1]), np.array([0.1])
    np.testing.assert_allclose(plant.step(x, u), m[:4, :4] @ x + m[:4, 4:] @ u, atol=1e-9)


def test_default_plants(vehicle, lq):
    assert default_plants(vehicle) == ["vehicle:mass=1650,mu=0.8", "rk4:substeps=10"]
    assert default_plants(lq) == ["lq:mass=1650,mu=0.8", "rk4:substeps=10"]
