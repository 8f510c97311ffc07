"""The README's two guides work as written: a problem and a policy of your own, by import path."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from harness.policies import load_policy

from harness.cli import main
from harness.dataset import DatasetError, build_dataset, load_dataset
from harness.problems import get_problem

PROBLEM = "examples.double_integrator:DoubleIntegrator"


def test_own_problem_is_solved_by_every_backend_and_round_trips():
    pb = get_problem(PROBLEM + ":dt=0.05")
    assert pb.dt == 0.05 and get_problem(pb.spec).dt == 0.05
    res = CliRunner().invoke(
        main, ["solve", "--problem", PROBLEM, "--x0", "1,0", "--ref", "0,0,0,0,0", "--json"]
    )
    assert res.exit_code == 0, res.output
    (rec,) = json.loads(res.output)
    assert rec["success"] and rec["u"][0] < 0  # brakes towards the reference


def test_own_problem_builds_a_dataset(tmp_path):
    build_dataset(tmp_path / "d", problem=PROBLEM, horizons=range(1, 6), samples=4, workers=1, progress=False)
    # the manifest alone may not choose code to import: the problem is named by the user
    with pytest.raises(DatasetError, match=f"name the problem yourself.*--problem {PROBLEM}"):
        load_dataset(tmp_path / "d")
    data = load_dataset(tmp_path / "d", problem=PROBLEM)
    assert data.problem.name == PROBLEM and all(data.success[n].all() for n in data.horizons)
    assert load_dataset(tmp_path / "d", problem=data.problem).problem is data.problem
    check = CliRunner().invoke(main, ["dataset", "check", str(tmp_path / "d")])
    assert check.exit_code == 1 and f"--problem {PROBLEM}" in check.output
    check = CliRunner().invoke(main, ["dataset", "check", str(tmp_path / "d"), "--problem", PROBLEM])
    assert check.exit_code == 0, check.output
    args = ["verify", "--policy", "zero", "--dataset", str(tmp_path / "d"), "--checks", "policy_error"]
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and f"--problem {PROBLEM}" in res.output
    res = CliRunner().invoke(main, [*args, "--problem", PROBLEM, "--out", str(tmp_path / "r")])
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert report["header"]["problem"]["name"] == PROBLEM
    # the zero policy never brakes: its e_N is far over the gate, and verify says so by exit code 1
    assert res.exit_code == 1 and not report["checks"]["policy_error"]["passed"], res.output


def test_own_policy_is_verified_and_fails_where_it_should(tmp_path):
    """The example law ignores the horizon (its doc says the e_N and Bellman checks expose it) and
    loses to exact MPC in closed loop, yet stays in its bounds: verify must say exactly that."""
    policy = load_policy("examples.my_policy:factory", "vehicle")
    u = policy.controls(np.zeros((3, 4)), np.ones((3, 5, 1)))
    assert u.shape == (3, 5, 1) and np.all(np.abs(u) <= 0.2)
    build_dataset(
        tmp_path / "d", "vehicle", horizons=range(1, 16), samples=8, seed=3, workers=1, progress=False
    )
    args = ["verify", "--policy", "examples.my_policy:factory", "--dataset", str(tmp_path / "d")]
    args += ["--checks", "bounds,policy_error,bellman,closed_loop", "--initial-states", "2", "--steps", "20"]
    args += ["--cycles", "7", "--workers", "1", "--out", str(tmp_path / "r")]
    res = CliRunner().invoke(main, args)
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    checks, thresholds = report["checks"], report["thresholds"]
    assert checks["bounds"]["passed"] and checks["bounds"]["violations"] == 0
    assert {name for name, check in checks.items() if not check["passed"]} == {
        "policy_error",
        "bellman",
        "closed_loop",
    }
    gated = [row for row in checks["policy_error"]["summary"] if row["N"] >= thresholds["error_from_horizon"]]
    assert gated and all(row["e"] > thresholds["max_error"] for row in gated)
    (row,) = checks["closed_loop"]["summary"]
    assert row["ratio"] - 1 > thresholds["max_cost_ratio"]  # worse than MPC, not better
    assert res.exit_code == 1 and not report["passed"], res.output
