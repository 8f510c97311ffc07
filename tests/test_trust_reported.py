"""A section whose gate is off is "reported, not gated": never a pass (report.json, report.md, the CLI,
the leaderboard), never a failure; and the constraint check bounds the share of violating
trajectories (one per initial state, the independent trials), with the share of steps beside it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from harness.policies.exact import ClosedFormPolicy

from harness import verify
from harness.checks import Check, Section
from harness.checks.constraints import tally
from harness.cli import main
from harness.dataset import build_dataset
from harness.experiments.leaderboard import method_summary, verify_numbers
from harness.experiments.records import VERIFY_TYPES, wrong_type
from harness.problems import get_problem
from harness.report import SCHEMA, check_verdicts, render_markdown, verify_status
from harness.stats import Guarantee, clopper_pearson_upper
from tests.test_trust_suite import _vehicle_mlp_row_after, committed_copy

#: the planted defect: 37% of the control range added on the upper half of the first state's box
DEFECT = 0.37
PLANTED = "tests.test_trust_reported:planted"
FALSIFY = {"falsify_budget": 8}


class Planted(ClosedFormPolicy):
    """The lq oracle, off by DEFECT of the control range where x0[0] is above the box's middle."""

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        u = super().controls(x0, ref)
        pb = self.problem
        upper = np.asarray(x0, dtype=float)[:, 0] > (pb.x0_low[0] + pb.x0_high[0]) / 2
        return u + DEFECT * (pb.u_max - pb.u_min) * upper[:, None, None]


def planted(problem):
    """``load_policy("tests.test_trust_reported:planted", problem)``."""
    return Planted(problem)


def run_falsify(out, policy=None, checks="falsify", **thresholds):
    return verify(
        policy or Planted(get_problem("lq")), checks=checks, out=out,
        problem="lq", horizons=[3], seed=0, progress=False, workers=1, thresholds={**FALSIFY, **thresholds},
    )  # fmt: skip


# -- (a) a gate that is off reports, it does not pass ----------------------------------------


def test_falsify_with_its_gate_off_finds_the_defect_and_reports_it_not_passed(tmp_path):
    report = run_falsify(tmp_path)
    section = report.sections["falsify"]
    assert section.details["horizons"][0]["search"]["worst_error"] >= DEFECT - 1e-9  # it found the defect
    assert section.verdict == "reported" and not section.passed and "max_worst_error" in section.reported
    assert [row["passed"] for row in section.summary] == [None]  # reported, not gated: no PASS cell
    assert not report.passed and report.verdict == "reported"  # nothing was gated: no pass
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["passed"] is False and saved["verdict"] == "reported"
    falsify = saved["checks"]["falsify"]
    assert falsify["passed"] is False and falsify["verdict"] == "reported" and falsify["reported"]
    markdown = (tmp_path / "report.md").read_text()
    assert "## falsify: REPORTED, NOT GATED" in markdown and "# Verification report: REPORTED" in markdown
    assert "## falsify: PASS" not in markdown
    assert verify_status(saved) != "passed" and not verify_status(saved).startswith("failed")


def test_the_same_search_with_the_gate_on_fails_the_defect(tmp_path):
    report = run_falsify(tmp_path, max_worst_error=0.1)
    assert report.sections["falsify"].verdict == "fail" and report.verdict == "fail"
    assert report.sections["falsify"].reported is None


def test_a_reported_section_beside_a_gated_pass_neither_passes_nor_fails(tmp_path):
    """The exact policy: bounds is gated and passes, falsify (gate off) is reported beside it."""
    report = run_falsify(tmp_path, policy="closed-form", checks="falsify,bounds")
    assert report.sections["bounds"].verdict == "pass" and report.sections["falsify"].verdict == "reported"
    assert report.passed and report.verdict == "pass"  # every gated section passed
    saved = json.loads((tmp_path / "report.json").read_text())
    assert verify_status(saved) == "passed; reported, not gated: falsify"
    rows = {row["check"]: row for row in check_verdicts(saved)}
    assert rows["bounds"]["verdict"] is True and rows["falsify"]["verdict"] == "REPORTED, NOT GATED"
    head = (tmp_path / "report.md").read_text().partition("\n## ")[0]
    assert head.startswith("# Verification report: PASS")
    assert "- reported, not gated (not a pass, not a failure): falsify" in head


def test_the_cli_exits_1_and_says_reported_when_nothing_was_gated(tmp_path):
    args = ["-q", "verify", "--policy", PLANTED, "--problem", "lq", "--checks", "falsify", "--horizons", "3",
            "--falsify-budget", "8", "--workers", "1", "--out", str(tmp_path)]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1, result.output
    assert "falsify: REPORTED, NOT GATED" in result.output and "verify: REPORTED, NOT GATED" in result.output
    assert "PASS" not in result.output


def test_help_documents_the_reported_verdict_in_the_exit_codes():
    text = CliRunner().invoke(main, ["verify", "--help"], terminal_width=200).output
    assert "REPORTED, NOT GATED" in text and "no check was gated" in text


class ReportOnly(Check):
    """A plugin that measures and never gates: it says so."""

    name = "report_only"

    def run(self, ctx):
        return Section(True, [{"share": 0.5, "passed": None}], reported="a measurement without a gate")


class ReportOnlyNonfinite(ReportOnly):
    """Ungated, but its always-gated part failed: a failure is a failure."""

    def run(self, ctx):
        return Section(False, [{"nonfinite": 1, "passed": False}], reported="a measurement without a gate")


def test_a_plugin_that_never_gates_is_reported_and_its_failure_still_fails(tmp_path):
    report = verify("zero", checks=[ReportOnly()], out=tmp_path / "a", problem="lq", progress=False)
    assert report.sections["report_only"].verdict == "reported" and report.verdict == "reported"
    failed = verify("zero", checks=[ReportOnlyNonfinite()], out=tmp_path / "b", problem="lq", progress=False)
    assert failed.sections["report_only"].verdict == "fail" and failed.verdict == "fail"


def _report(**sections):
    return {"schema": SCHEMA, "passed": False, "complete": True, "verdict": "reported", "checks": sections}


REPORTED = {"passed": False, "verdict": "reported", "reported": "gate off", "summary": [{"passed": None}]}
PASSED = {"passed": True, "verdict": "pass", "summary": [{"passed": True}]}


def test_verify_status_never_counts_a_reported_section_as_a_pass_or_a_failure():
    assert verify_status(_report(falsify=REPORTED)) == "reported, not gated: falsify (no check was gated)"
    mixed = {**_report(bounds=PASSED, falsify=REPORTED), "passed": True, "verdict": "pass"}
    assert verify_status(mixed) == "passed; reported, not gated: falsify"
    failed = _report(bounds={**PASSED, "passed": False, "verdict": "fail"}, falsify=REPORTED)
    assert verify_status(failed) == "failed: bounds; reported, not gated: falsify"
    fake = {**_report(falsify=REPORTED), "passed": True}  # passed with nothing gated is not a pass
    assert verify_status(fake).startswith("damaged verify report")
    claimed = _report(falsify={**REPORTED, "passed": True})
    assert verify_status(claimed).startswith("damaged verify report")
    markdown = render_markdown({**mixed, "header": {"versions": {}, "python": "", "date": "", "cpu": ""}})
    assert "## falsify: REPORTED, NOT GATED" in markdown and "**Reported, not gated**" in markdown


def test_the_leaderboard_shows_a_reported_check_apart_from_passes_and_failures(tmp_path):
    copy = committed_copy(tmp_path)

    def report_bounds(report):
        report["checks"]["bounds"].update(passed=False, verdict="reported", reported="planted: gate off")

    row = _vehicle_mlp_row_after(copy, report_bounds)
    assert row["status"] == "passed; reported, not gated: bounds"
    board = (copy / "leaderboard.md").read_text()
    failing = next((line for line in board.splitlines() if line.startswith("Failing:")), "")
    assert "`vehicle` mlp" not in failing  # not a failure
    mlp = next(line for line in board.splitlines() if line.startswith("- **mlp**"))
    assert "vehicle" in mlp.partition("every verify gate on")[2]  # its gated checks all passed
    shown = next(line for line in board.splitlines() if line.startswith("Reported, not gated"))
    assert "`vehicle` mlp: bounds" in shown  # and shown apart
    tables = [{"problem": "vehicle", "policies": [{"method": "mlp", "status": "reported, not gated: x"}]}]
    assert "every verify gate on none" in method_summary(tables)[0]


# -- (b) the constraint bound is over trajectories, not steps ------------------------------------


def test_one_trajectory_violating_at_many_steps_is_one_trial_not_forty():
    """20 trajectories x 50 steps, one of them over the constraint at 40 steps: 1 of 20 trajectories."""
    h = np.full((20, 50, 1), -1.0)
    h[7, 10:, 0] = 0.5
    t = tally(h, ("a",), 1e-6, guarantee=Guarantee(eps=1.0, mu=0.05, delta=0.05))
    assert (t["trajectories"], t["violating_trajectories"], t["trajectory_share"]) == (20, 1, 0.05)
    assert t["trajectory_ucb95"] == clopper_pearson_upper(1, 20, 0.95)  # 0.22, not 0.052 for 40 of 1000
    assert (t["steps"], t["violating_steps"], t["step_share"]) == (1000, 40, 0.04)
    assert not any("ucb" in k or "upper" in k for k in t if k.startswith("step"))  # steps: no bound
    assert "share_ucb95" not in t
    assert (t["guarantee"]["n"], t["guarantee"]["k"]) == (20, 1)  # the certificate counts trajectories too


def test_every_trajectory_violating_once_is_a_share_of_one():
    """10 trajectories x 100 steps, each over once: 1% of steps, but every initial state violates."""
    h = np.full((10, 100, 1), -1.0)
    h[np.arange(10), np.arange(10) * 7, 0] = 1.0
    t = tally(h, ("a",), 1e-6)
    assert t["step_share"] == 0.01 and t["trajectory_share"] == 1.0 and t["trajectory_ucb95"] == 1.0


def test_steps_of_ragged_trajectories_are_grouped_by_their_initial_state():
    """Rollouts of N = 1 and N = 2 from samples 0 and 2 (sample 1 unsolved): 2 initial states."""
    h = np.array([[-1.0], [2.0], [-1.0], [-1.0], [-1.0], [-1.0]])  # sample 0 at N=1 violates
    t = tally(h, ("a",), 1e-6, units=np.array([0, 2, 0, 0, 2, 2]))
    assert (t["trajectories"], t["violating_trajectories"], t["steps"], t["violating_steps"]) == (2, 1, 6, 1)


@pytest.fixture(scope="module")
def di_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "di"
    build_dataset(out, "double_integrator", horizons=range(1, 4), samples=4, workers=1, progress=False)
    return out


def test_the_check_bounds_initial_states_and_says_what_the_bound_means(di_data, tmp_path):
    report = verify(
        "tests.policies_for_tests:full_throttle", di_data, ["constraints"], tmp_path, progress=False,
        cycles=[2, 3], steps=12, initial_states=3, workers=1,
    )  # fmt: skip
    section = report.sections["constraints"]
    closed, opened = section.details["closed_loop"], section.details["open_loop"]
    assert closed["policy"]["trajectories"] == 3 and closed["policy"]["steps"] == 2 * 3 * 12
    assert opened["policy"]["trajectories"] == 4 and opened["policy"]["steps"] == 4 * (1 + 2 + 3)
    for c in closed["cycles"]:
        assert c["policy"]["trajectories"] == 3
    k = closed["policy"]["violating_trajectories"]
    assert closed["policy"]["trajectory_ucb95"] == clopper_pearson_upper(k, 3, 0.95)
    row = section.summary[2]
    assert row["mode"] == "closed loop" and row["trajectory_ucb95"] == closed["policy"]["trajectory_ucb95"]
    assert "share_ucb95" not in row and "step_share" in row
    assert "with 95% confidence at most" in section.description and "initial states" in section.description
    assert "independent trials" not in section.description
    saved = json.loads((tmp_path / "report.json").read_text())
    assert wrong_type(saved, VERIFY_TYPES) is None
    numbers = verify_numbers(saved, saved["checks"])
    assert numbers["violation_state_ub95"] == closed["policy"]["trajectory_ucb95"]
    assert numbers["violation_share"] == closed["policy"]["step_share"]


def test_falsify_searches_the_sampler_the_dataset_was_drawn_with(tmp_path):
    """A dataset drawn from a narrower x0 box: falsify searches that box, not the problem's."""
    box = {"x0": {"low": [0.1, 0.01, 0.1, 0.1], "high": [0.2, 0.02, 0.2, 0.2]}}
    build_dataset(tmp_path / "d", "lq", horizons=[1], samples=2, sampler=box, workers=1, progress=False)
    report = verify(
        "closed-form", tmp_path / "d", "falsify", tmp_path / "r", progress=False, workers=1, seed=0,
        thresholds={"falsify_budget": 2, "max_worst_error": 1e-6},
    )  # fmt: skip
    section = report.sections["falsify"]
    assert section.details["sampler"]["x0"] == box["x0"]
    worst = np.array(section.details["horizons"][0]["search"]["worst_x0"])
    assert np.all((worst >= box["x0"]["low"]) & (worst <= box["x0"]["high"]))


def test_falsify_gates_the_worst_of_the_search_and_the_random_samples():
    from harness.checks.falsify import row_passed

    def arm(error, nonfinite=0):
        return {"worst_error": error, "nonfinite_policy_outputs": nonfinite}

    assert row_passed(arm(0.5), arm(0.4), 0.6) is True
    assert row_passed(arm(0.53), arm(0.9997), 0.6) is False  # the search missed what random found
    assert row_passed(arm(0.5), arm(float("nan")), 0.6) is False
    assert row_passed(arm(0.5), arm(0.4, nonfinite=1), 0.6) is False
    assert row_passed(arm(0.9), arm(0.9), 0) is None and row_passed(arm(0.1), arm(0.1, 1), 0) is False
