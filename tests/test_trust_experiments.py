"""The reports read a run's files as data: a damaged or foreign file is one line (exit 2) or a row that
says why it is not measured, never a traceback, a missing row or a claim flipped by a NaN.

Each test damages a copy of a committed run (reports/reproduce, reports/suite) and runs the report
on it; the intact copy is the positive control (it reports, exit 0).
"""

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.experiments.claims import AS_WELL_AS_MPC, RTI, SPEED

ROOT = Path(__file__).resolve().parents[1]


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture
def reproduce_run(tmp_path):
    out = tmp_path / "reproduce"
    shutil.copytree(ROOT / "reports" / "reproduce", out, ignore=shutil.ignore_patterns("*.png", "dataset"))
    return out


@pytest.fixture
def suite_run(tmp_path):
    out = tmp_path / "suite"
    skip = shutil.ignore_patterns("*.png", "dataset", "*.pt")
    shutil.copytree(ROOT / "reports" / "suite", out, ignore=skip)
    return out


def edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def claims_of(out: Path) -> dict[str, dict]:
    return {row["claim"]: row for row in json.loads((out / "claims.json").read_text())}


def test_an_intact_copy_reports(reproduce_run, suite_run):
    assert cli("reproduce", "--report-only", "--out", reproduce_run).exit_code == 0
    assert len(claims_of(reproduce_run)) == 6
    assert cli("suite", "report", "--out", suite_run).exit_code == 0


@pytest.mark.parametrize(
    "change, why",
    [
        (lambda d: d["checks"]["policy_error"]["horizons"][-1].update(e=float("nan")), "finite number"),
        (lambda d: d["checks"]["closed_loop"]["cycles"][0].update(ratio=float("inf")), "finite number"),
        (lambda d: (cycles := d["checks"]["closed_loop"]["cycles"]).append({**cycles[0]}), "twice"),
        (lambda d: d["thresholds"].update(max_error="x"), "max_error"),
        (lambda d: d.update(header="x"), "header"),
        (lambda d: d["checks"]["policy_error"].update(figures=["../../../README.md"]), "inside the report"),
    ],
    ids=["nan-e", "inf-ratio", "duplicate-c", "threshold-type", "header-type", "figure-outside"],
)
def test_a_damaged_verify_report_is_one_line_not_a_claim(reproduce_run, suite_run, change, why):
    """A NaN once counted as "not there" and turned "not held" into "held"; a duplicate c hid a
    deviation; a threshold of the wrong type was a traceback."""
    edit(reproduce_run / "verify" / "report.json", change)
    res = cli("reproduce", "--report-only", "--out", reproduce_run)
    assert res.exit_code == 2 and why in res.output and "Traceback" not in res.output, res.output
    report = next((suite_run / "vehicle" / "verify").glob("*/report.json"))
    edit(report, change)
    assert cli("suite", "report", "--out", suite_run).exit_code == 0
    board = json.loads((suite_run / "leaderboard.json").read_text())
    rows = [r for t in board["problems"] for r in t["policies"] if t["problem"] == "vehicle"]
    damaged = [r for r in rows if r["method"] == report.parent.name]
    assert damaged[0]["status"].startswith("damaged verify report") and why in damaged[0]["status"]


@pytest.mark.parametrize(
    "change",
    [
        lambda rec: rec.update(e_N="x"),
        lambda rec: rec["e_N"].update({"5": "x"}),
        lambda rec: rec["e_N"].pop("15"),
        lambda rec: rec.pop("wall_s"),
        lambda rec: rec.update(iteration="ten"),
    ],
    ids=["e_N-text", "e-text", "missing-N", "no-wall", "iteration-text"],
)
def test_a_training_log_of_the_wrong_types_is_one_line(reproduce_run, change):
    log = reproduce_run / "train" / "rmpc-paper.jsonl"
    lines = log.read_text().splitlines()
    evaluations = [i for i, line in enumerate(lines) if '"e_N"' in line]
    rec = json.loads(lines[evaluations[1]])
    change(rec)
    lines[evaluations[1]] = json.dumps(rec)
    log.write_text("\n".join(lines) + "\n")
    res = cli("reproduce", "--report-only", "--out", reproduce_run)
    assert res.exit_code == 2 and f":{evaluations[1] + 1}:" in res.output, res.output
    assert "damaged" in res.output and "Traceback" not in res.output


def test_every_claim_has_its_row_when_its_numbers_are_missing(reproduce_run):
    """Sections and files that are not there leave rows that say so (they used to vanish)."""
    edit(reproduce_run / "verify" / "report.json", lambda d: d["checks"].pop("closed_loop"))
    (reproduce_run / "bench" / "benchmarks" / "reproduce.json").write_text("{not json")
    (reproduce_run / "bench" / "benchmarks" / "zzz.json").write_text("{}")  # a stray file: not the stage's
    (reproduce_run / "train" / "rmpc-paper.jsonl").write_text("")
    assert cli("reproduce", "--report-only", "--out", reproduce_run).exit_code == 0
    rows = claims_of(reproduce_run)
    missing = [r for c, r in rows.items() if "verified" not in c]
    assert len(rows) == 6 and all(r["verdict"] == "not measured" for r in missing)
    assert "no closed_loop section" in rows[AS_WELL_AS_MPC]["measured"]
    assert "cannot be used" in rows[f"{SPEED} = 15"]["measured"] and "cannot be used" in rows[RTI]["measured"]
    assert "incomplete verify report" in (reproduce_run / "report.md").read_text()


def test_another_experiments_run_record_is_refused(reproduce_run, suite_run):
    shutil.copy(suite_run / "run.json", reproduce_run / "run.json")
    res = cli("reproduce", "--report-only", "--out", reproduce_run)
    assert res.exit_code == 2 and "not a reproduce run" in res.output
    board = (suite_run / "leaderboard.md").read_bytes()
    shutil.copy(ROOT / "reports" / "reproduce" / "run.json", suite_run / "run.json")
    res = cli("suite", "report", "--out", suite_run)
    assert res.exit_code == 2 and "not a suite run" in res.output
    assert (suite_run / "leaderboard.md").read_bytes() == board


def test_suite_report_checks_the_readme_before_it_writes(suite_run, tmp_path):
    (suite_run / "leaderboard.md").write_text("STALE")
    readme = tmp_path / "README.md"
    readme.write_text("<!-- suite:start -->\nno end marker\n")
    res = cli("suite", "report", "--out", suite_run, "--readme", readme)
    assert res.exit_code == 2 and "markers" in res.output
    assert (suite_run / "leaderboard.md").read_text() == "STALE"  # nothing half-written


def test_suite_run_refuses_a_problem_its_record_could_not_name(tmp_path):
    """A run record may name registered problems only (it never chooses code to import): a problem by
    import path is refused before the run, not after its stages when the report reads the record."""
    mine = "examples.double_integrator:DoubleIntegrator"
    res = cli("suite", "run", "--profile", "tiny", "--problems", mine, "--out", tmp_path / "out", "--dry-run")
    assert res.exit_code == 2 and "import path" in res.output and not (tmp_path / "out").exists()
