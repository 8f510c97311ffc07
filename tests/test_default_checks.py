"""``harness verify`` with its default checks works on any problem, including one of the user's own."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.dataset import build_dataset
from harness.ops import numpy_ops
from harness.plants import PlantError, default_plants, parse_plant
from harness.problems import get_problem
from harness.verification import Settings, plan
from tests.policies_for_tests import Pendulum

PENDULUM = "tests.policies_for_tests:Pendulum"
CART = "tests.policies_for_tests:DragCart"


class PerturbedPendulum(Pendulum):
    """The pendulum with a documented default mismatch: a 10% shorter arm."""

    plant_perturbation = {"g_over_l": 10.8}


def test_user_problem_without_a_plant_runs_the_default_checks(tmp_path):
    data, out = tmp_path / "data", tmp_path / "report"
    build_dataset(data, PENDULUM, horizons=range(1, 4), samples=3, workers=1, progress=False)
    result = CliRunner().invoke(
        main,
        ["-q", "verify", "--policy", "solver:ipopt", "--problem", PENDULUM, "--dataset", str(data),
         "--cycles", "2", "--initial-states", "2", "--steps", "8", "--workers", "1", "--out", str(out),
         "--error-from-horizon", "1", "--cost-from-cycles", "1"],  # gates on the rows this toy run has
    )  # fmt: skip
    assert result.exit_code == 0, result.output  # exact MPC as the policy passes everything that ran
    report = json.loads((out / "report.json").read_text())
    assert report["complete"] and "plant" in report["checks"] and "constraints" in report["checks"]
    plant = report["checks"]["plant"]
    assert plant["passed"] and plant["plants"] == {} and plant["figures"] == []
    assert f"no default mismatched plant for '{PENDULUM}'" in plant["skipped"]
    assert "no continuous-time model" in plant["skipped"] and "give --plant SPEC" in plant["skipped"]
    markdown = (out / "report.md").read_text()
    assert "## plant: PASS" in markdown and "Skipped (passes, nothing was run)" in markdown


def test_continuous_time_problem_gets_a_finer_rk4_plant_by_default(tmp_path):
    ctx, _ = plan("zero", None, ["plant"], tmp_path, None, Settings(problem=CART, progress=False))
    assert ctx.plants == ["rk4:substeps=20"]  # ten times the model's own 2 RK4 steps
    model, x, u = ctx.problem, np.array([[0.3, 1.5]]), np.array([[-1.0]])
    plant = parse_plant(ctx.plants[0], model).step(x, u)
    exact = parse_plant("rk4:substeps=200", model).step(x, u)
    model_error = np.abs(model.step(x, u, numpy_ops) - exact).max()
    assert model_error > 1e-5 and np.abs(plant - exact).max() < model_error / 100  # finer, so mismatched


def test_euler_model_gets_ten_rk4_steps_and_a_declared_perturbation():
    assert default_plants(get_problem("vehicle")) == ["vehicle:mass=1650,mu=0.8", "rk4:substeps=10"]
    pendulum = PerturbedPendulum()
    pendulum.name = "tests.test_default_checks:PerturbedPendulum"  # named by import path, colon and all
    (spec,) = default_plants(pendulum)
    assert spec == "tests.test_default_checks:PerturbedPendulum:g_over_l=10.8"
    plant = parse_plant(spec, pendulum)
    assert plant.dynamics.params.g_over_l == 10.8 and pendulum.params.g_over_l == 9.81
    x, u = np.array([[0.4, 0.0]]), np.array([[0.0]])
    assert not np.allclose(plant.step(x, u), pendulum.step(x, u, numpy_ops))
    assert default_plants(Pendulum()) == []


@pytest.mark.parametrize("declared", [{"g_over_l": "short"}, [("g_over_l", 9.0)], {"g_over_l": True}])
def test_a_malformed_perturbation_is_refused_in_one_line(declared):
    class Bad(Pendulum):
        plant_perturbation = declared

    with pytest.raises(PlantError, match="plant_perturbation must map parameter names to numbers"):
        default_plants(Bad())
