"""Checks written outside the harness: by import path (in the repository and in a package on
PYTHONPATH outside it) and by entry point; each adds a section and its FAIL fails the run."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness.cli import main

SMALL = ["--problem", "vehicle", "--cycles", "5", "--initial-states", "2", "--steps", "20"]
REPO = Path(__file__).resolve().parent.parent

PACKAGE = """
from harness.checks.base import Check, Section, Threshold

LIMIT = Threshold("max_saturation", 0.5, "Largest share of controls at a bound.")


class Saturation(Check):
    name = "saturation"
    needs = frozenset({"closed_loop"})
    thresholds = (LIMIT,)

    def run(self, ctx):
        u = ctx.policy.controls(ctx.x0, ctx.x0[:, None, :1].repeat(max(ctx.cycles), axis=1))
        share = float((abs(u) >= ctx.problem.u_max - 1e-12).mean())
        limit = ctx.thresholds["max_saturation"]
        return Section(share <= limit, [{"share": share, "passed": share <= limit}], {"share": share})
"""


def run_cli(*args):
    return CliRunner().invoke(main, ["-q", "verify", *map(str, args)])


def test_example_check_by_import_path(tmp_path):
    args = ["--policy", "examples.my_policy:factory", *SMALL, "--checks", "examples.my_check:ControlRate"]
    good = run_cli(*args, "--out", tmp_path / "a")
    assert good.exit_code == 0, good.output
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert list(report["checks"]) == ["control_rate"] and report["thresholds"]["max_control_rate"] == 0.5
    assert "## control_rate: PASS" in (tmp_path / "a" / "report.md").read_text()
    assert (tmp_path / "a" / "control_rate.png").is_file()
    bad = run_cli(*args, "--threshold", "max_control_rate=0", "--out", tmp_path / "b")
    assert bad.exit_code == 1, bad.output
    assert not json.loads((tmp_path / "b" / "report.json").read_text())["checks"]["control_rate"]["passed"]


@pytest.mark.parametrize(
    "spec, message",
    [
        ("examples.my_check:Nope", "cannot import check"),
        ("examples.my_policy:factory", "not a harness Check"),
    ],
)
def test_bad_check_paths_exit_2(spec, message, tmp_path):
    result = run_cli("--policy", "zero", *SMALL, "--checks", spec, "--out", tmp_path)
    assert result.exit_code == 2 and message in result.output


def _outside_package(root: Path, entry_point: bool) -> dict[str, str]:
    """``extcheck`` under ``root`` (outside the repository), optionally registered by entry point."""
    (root / "extcheck").mkdir(parents=True)
    (root / "extcheck" / "__init__.py").write_text(textwrap.dedent(PACKAGE))
    if entry_point:
        info = root / "extcheck-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: extcheck\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text("[harness.checks]\nsaturation = extcheck:Saturation\n")
    return {**os.environ, "PYTHONPATH": str(root)}


def _harness(env, cwd, *args):
    return subprocess.run(
        [sys.executable, "-m", "harness", "-q", *map(str, args)],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
    )


@pytest.mark.parametrize("entry_point", [False, True])
def test_check_from_a_package_outside_the_repository(tmp_path, entry_point):
    env = _outside_package(tmp_path / "site", entry_point)
    check = "saturation" if entry_point else "extcheck:Saturation"
    # the zero policy never saturates; a threshold below zero cannot be met
    base = ["verify", "--policy", "zero", *SMALL, "--checks", f"{check},bounds"]
    ok = _harness(env, tmp_path, *base, "--out", tmp_path / "ok")
    assert ok.returncode == 0, ok.stderr
    report = json.loads((tmp_path / "ok" / "report.json").read_text())
    assert list(report["checks"]) == ["saturation", "bounds"]  # plugins before bounds
    gate = ["--max-saturation", "-1"] if entry_point else ["--threshold", "max_saturation=-1"]
    failed = _harness(env, tmp_path, *base, *gate, "--out", tmp_path / "fail")
    assert failed.returncode == 1, failed.stderr
    assert "== saturation: FAIL ==" in failed.stdout
    if entry_point:  # a registered check's thresholds are options, documented in --help
        assert "--max-saturation" in _harness(env, tmp_path, "verify", "--help").stdout
