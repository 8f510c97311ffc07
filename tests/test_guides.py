"""The README's two guides work as written: a problem and a policy of your own, by import path."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.dataset import DatasetError, build_dataset, load_dataset
from harness.problems import get_problem
from policies import load_policy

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
    assert res.exit_code in (0, 1), res.output
    assert json.loads((tmp_path / "r" / "report.json").read_text())["header"]["problem"]["name"] == PROBLEM


def test_own_policy_is_verified_and_fails_where_it_should(tmp_path):
    policy = load_policy("examples.my_policy:factory", "vehicle")
    u = policy.controls(np.zeros((3, 4)), np.ones((3, 5, 1)))
    assert u.shape == (3, 5, 1) and np.all(np.abs(u) <= 0.2)
    args = [
        "verify",
        "--policy",
        "examples.my_policy:factory",
        "--problem",
        "vehicle",
        "--checks",
        "bounds,closed_loop",
    ]
    args += [
        "--initial-states",
        "2",
        "--steps",
        "20",
        "--cycles",
        "7",
        "--workers",
        "1",
        "--out",
        str(tmp_path),
    ]
    res = CliRunner().invoke(main, args)
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["checks"]["bounds"]["passed"]
    assert res.exit_code == (0 if report["passed"] else 1)
