"""``harness verify`` end to end: exit codes 0/1/2, the report files and their schema."""

import json

import numpy as np
import pytest
from click.testing import CliRunner
from harness.policies.exact import ZeroPolicy

from harness import verify as run_verify
from harness.checks import VerifyError
from harness.cli import main
from harness.dataset import build_dataset
from harness.problems import get_problem

SMALL = ["--initial-states", "2", "--steps", "15", "--workers", "1"]
NO_PLANT = "policy_error,bellman,closed_loop,bounds"


def vehicle_zero():
    """A policy factory bound to the vehicle (for the mismatched-problem test)."""
    return ZeroPolicy(get_problem("vehicle"))


def short_zero(problem):
    policy = ZeroPolicy(problem)
    policy.max_cycles = 3
    return policy


@pytest.fixture(scope="module")
def lq_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "lq"
    build_dataset(out, "lq", horizons=range(1, 9), samples=8, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def vehicle_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "vehicle"
    build_dataset(out, "vehicle", horizons=range(1, 8), samples=5, workers=1, progress=False)
    return out


def verify(*args):
    return CliRunner().invoke(main, ["-q", "verify", *map(str, args)])


def test_exact_lq_policy_passes_every_check(lq_data, tmp_path):
    out = tmp_path / "report"
    result = verify("--policy", "closed-form", "--dataset", lq_data, "--cycles", "2,8", "--out", out, *SMALL)
    assert result.exit_code == 0, result.output
    assert "== policy_error: PASS ==" in result.output and "verify: PASS" in result.output
    report = json.loads((out / "report.json").read_text())
    assert report["passed"] and report["complete"] and report["schema"] == "harness.verify/2"
    assert list(report["checks"]) == [
        "policy_error",
        "bellman",
        "closed_loop",
        "plant",
        "constraints",
        "bounds",
    ]
    checks = report["checks"]
    assert {"N", "e", "ci_low", "ci_high", "passed"} <= set(checks["policy_error"]["horizons"][0])
    assert max(h["e"] for h in checks["policy_error"]["horizons"]) < 1e-9
    assert {"N", "cost_gap_mean", "sequence_error_max"} <= set(checks["bellman"]["horizons"][0])
    cycle = checks["closed_loop"]["cycles"][1]
    assert {"c", "L_policy_mean", "L_policy_ci", "L_mpc_mean", "L_mpc_ci"} <= set(cycle)
    assert cycle["L_policy_mean"] == pytest.approx(cycle["L_mpc_mean"], rel=1e-7)
    head = report["header"]
    assert (
        head["dataset_hash"]
        and head["problem"]["name"] == "lq"
        and head["cpu"]
        and head["versions"]["casadi"]
    )
    markdown = (out / "report.md").read_text()
    for section in report["checks"].values():
        for figure in section["figures"]:
            assert (out / figure).is_file() and f"({figure})" in markdown
    assert "## closed_loop: PASS" in markdown


def test_exact_solver_policy_passes_against_an_ipopt_dataset(vehicle_data, tmp_path):
    result = verify(
        "--policy", "solver:ipopt", "--dataset", vehicle_data, "--checks", NO_PLANT,
        "--cycles", "7", "--out", tmp_path, *SMALL,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    checks = json.loads((tmp_path / "report.json").read_text())["checks"]
    assert max(h["e"] for h in checks["policy_error"]["horizons"]) < 1e-6
    assert max(abs(h["cost_gap_mean"]) for h in checks["bellman"]["horizons"]) < 1e-6


def test_zero_policy_fails_with_exit_1(vehicle_data, tmp_path):
    result = verify(
        "--policy", "zero", "--dataset", vehicle_data, "--checks", NO_PLANT,
        "--cycles", "7", "--out", tmp_path, *SMALL,
    )  # fmt: skip
    assert result.exit_code == 1, result.output
    report = json.loads((tmp_path / "report.json").read_text())
    assert not report["passed"]
    assert not report["checks"]["policy_error"]["passed"] and not report["checks"]["closed_loop"]["passed"]
    assert report["checks"]["bounds"]["passed"]  # zero is inside the bounds: each check judges its own
    assert "FAIL" in result.output and "verify: FAIL" in result.output


def test_initial_states_file_and_plant(lq_data, tmp_path):
    states = tmp_path / "x0.jsonl"
    states.write_text('{"x0": [0.5, 0, 0, 0]}\n\n{"x0": [-0.5, 0.1, 0, 0]}\n')
    result = verify(
        "--policy", "closed-form", "--dataset", lq_data, "--checks", "plant", "--plant", "lq:mass=1700",
        "--initial-states-file", states, "--cycles", "8", "--out", tmp_path / "r", *SMALL,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    section = json.loads((tmp_path / "r" / "report.json").read_text())["checks"]["plant"]
    assert section["plants"]["lq:mass=1700"]["initial_states"] == [[0.5, 0, 0, 0], [-0.5, 0.1, 0, 0]]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--checks", "policy_error,speed"], "unknown check(s) speed"),
        (["--cycles", "0-3"], "1 <= A <= B"),
        (["--cycles", "seven"], "--cycles must be an integer"),
        (["--horizons", "12"], "no horizon(s) [12]"),
        (["--plant", "bicycle"], "unknown plant"),
        (["--plant", "rk4:substeps=0"], "substeps must be >= 1"),
        (["--reference", "square:period=2"], "unknown reference"),
        (["--mpc-solver", "cplex"], "unknown solver"),
        (["--initial-states-file", "missing.jsonl"], "cannot read"),
        (["--checks", "anytime"], "budget"),
        (["--steps", "0"], "must be >= 1"),
    ],
)
def test_bad_input_exits_2_before_any_work(lq_data, tmp_path, args, message):
    result = verify("--policy", "closed-form", "--dataset", lq_data, "--out", tmp_path / "r", *args)
    assert result.exit_code == 2, result.output
    assert message in result.output and result.output.count("\n") == 1
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "policy, message",
    [
        ("tests.test_verify_cli:vehicle_zero", "is for problem"),
        ("tests.test_verify_cli:short_zero", "at most 3 cycles"),
        ("rmpc:missing.pt", "missing.pt"),
        ("warp-drive", "unknown policy"),
    ],
)
def test_bad_policies_exit_2(lq_data, tmp_path, policy, message):
    result = verify("--policy", policy, "--dataset", lq_data, "--out", tmp_path / "r")
    assert result.exit_code == 2, result.output
    assert message in result.output


def test_cycles_only_matter_for_closed_loop_checks(lq_data, tmp_path):
    args = ("--policy", "tests.test_verify_cli:short_zero", "--dataset", lq_data, "--out", tmp_path)
    assert verify(*args, "--checks", "policy_error", "--horizons", "1-3", "--error-from", "1").exit_code == 1
    assert "at most 3 cycles" in verify(*args, "--checks", "closed_loop", "--horizons", "1-3").output


def test_bad_lines_and_missing_inputs_exit_2(lq_data, tmp_path):
    states = tmp_path / "x0.jsonl"
    states.write_text('{"x0": [0.5, 0, 0, 0]}\n{"x0": [1, 2]}\n')
    result = verify("--policy", "zero", "--dataset", lq_data, "--initial-states-file", states)
    assert result.exit_code == 2 and "x0.jsonl:2" in result.output
    assert verify("--policy", "zero", "--dataset", tmp_path / "nowhere").exit_code == 2
    assert "need --dataset" in verify("--policy", "zero", "--checks", "bellman").output
    assert verify("--dataset", lq_data).exit_code == 2  # neither --policy nor --bellman


def test_anytime_inputs_are_checked_before_any_work(tmp_path):
    base = ("--policy", "zero", "--problem", "vehicle", "--checks", "anytime", "--out", tmp_path / "r")
    assert "needs a recurrent" in verify(*base, "--budget-ms", "0.2").output
    assert (
        "unknown budget profile" in verify(*base, "--budget-ms", "0.2", "--budget-profile", "wobbly").output
    )
    assert verify(*base, "--budget-ms", "0.2").exit_code == 2 and not (tmp_path / "r").exists()


def test_bad_input_keeps_an_earlier_report(lq_data, tmp_path):
    good = verify(
        "--policy", "closed-form", "--dataset", lq_data, "--checks", "policy_error", "--out", tmp_path
    )
    assert good.exit_code == 0
    before = (tmp_path / "report.json").read_text()
    assert (
        verify(
            "--policy", "closed-form", "--dataset", lq_data, "--checks", "nope", "--out", tmp_path
        ).exit_code
        == 2
    )
    assert (tmp_path / "report.json").read_text() == before


def test_dataset_bellman_without_a_policy(lq_data):
    result = verify("--dataset", lq_data, "--bellman", "--tol", "1e-9", "--samples", "3", "--workers", "1")
    assert result.exit_code == 0, result.output


def test_verify_python_entry_point(lq_data, tmp_path):
    report = run_verify(
        "closed-form", lq_data, ["closed_loop"], tmp_path, {"max_cost_ratio": 1e-6}, cycles=[8],
        initial_states=2, steps=10, workers=1, progress=False,
    )  # fmt: skip
    assert report.passed and list(report.sections) == ["closed_loop"]
    assert np.isfinite(report.sections["closed_loop"].details["cycles"][0]["L_policy_mean"])
    assert json.loads((tmp_path / "report.json").read_text()) == json.loads(json.dumps(report.as_dict()))
    with pytest.raises(VerifyError, match="unknown check"):
        run_verify("closed-form", lq_data, "timing", tmp_path)
    with pytest.raises(VerifyError, match="unknown threshold"):
        run_verify("closed-form", lq_data, "bounds", tmp_path, {"max_eror": 0.1})
    with pytest.raises(TypeError, match="unknown setting"):
        run_verify("closed-form", lq_data, "bounds", tmp_path, cycels=[3])
