"""Every built-in problem runs the whole pipeline: a dataset builds, exact MPC as a policy passes
verify's default checks, and the problem describes itself for ``harness problems``."""

import json

import pytest
from click.testing import CliRunner

import harness
from harness.cli import main
from harness.dataset import build_dataset
from harness.problems import BUILTIN, get_problem


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_a_dataset_builds_and_exact_mpc_passes_every_default_check(name, tmp_path):
    summary = build_dataset(
        tmp_path / "data", problem=name, samples=2, horizons=range(1, 4), workers=1, progress=False
    )
    assert summary["complete"] and summary["failures"] == {"ipopt": {}}, summary["failures"]
    report = harness.verify(
        "solver:ipopt",
        tmp_path / "data",
        "all",
        tmp_path / "verify",
        {"error_from_horizon": 1, "cost_from_cycles": 1},  # gates on the rows this toy run has
        cycles=[3],
        steps=6,
        initial_states=1,
        workers=1,
        progress=False,
    )
    failed = [n for n, s in report.sections.items() if not s.passed]
    assert report.passed, failed
    assert set(report.sections) >= {
        "policy_error",
        "bellman",
        "closed_loop",
        "plant",
        "constraints",
        "bounds",
    }


def test_harness_problems_lists_every_builtin_with_its_contract():
    res = CliRunner().invoke(main, ["problems", "--json"])
    assert res.exit_code == 0, res.output
    rows = {row["name"]: row for row in map(json.loads, res.output.splitlines())}
    assert set(BUILTIN) <= set(rows)
    for name, row in rows.items():
        pb = get_problem(name)
        assert (row["n_x"], row["n_u"], row["n_r"], row["N_max"]) == (pb.n_x, pb.n_u, pb.n_r, pb.N_max)
        assert row["source"] and len(row["constraints"]) == pb.n_h
        assert all(lo < hi for lo, hi in zip(row["u_min"], row["u_max"], strict=True))
    table = CliRunner().invoke(main, ["problems"]).output
    assert all(f"| `{name}` |" in table for name in BUILTIN)
    bad = CliRunner().invoke(main, ["problems", "no_such_problem"])
    assert bad.exit_code == 2 and "unknown problem" in bad.output
