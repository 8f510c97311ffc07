"""`harness reproduce` end to end at toy sizes: every stage, every figure, the claims table first."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from harness.experiments.claims import RTI as RTI_CLAIM
from harness.experiments.profiles import resolve
from harness.experiments.reproduce import PROFILES, claim_rows, training_curves

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    cmd = [sys.executable, "-m", "harness", "-q", "reproduce", "--profile", "tiny", "--out", str(out)]
    first = subprocess.run(cmd, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr[-2000:]
    return out, cmd, first


def test_report_opens_with_the_claims_table(tiny_run):
    out, _, _ = tiny_run
    lines = (out / "report.md").read_text().splitlines()
    assert lines[0].startswith("# Reproducing") and lines[2] == "<!-- summary:start -->"
    assert (
        lines[3] == "## The paper's claims against this run" and lines[5] == "| claim | measured | verdict |"
    )
    rows = json.loads((out / "claims.json").read_text())
    claims_made = " ".join(r["claim"] for r in rows)
    words_in_claims = (
        "after 1e4 iterations",
        "as well as ipopt",
        "more recurrent cycles",
        "5x faster",
        "SQP-RTI",
    )
    for words in words_in_claims:
        assert words in claims_made
    # 20 iterations are not the paper's 1e4: the table must say so rather than claim a verdict
    assert rows[0]["verdict"].startswith("not reached")


def test_every_figure_is_made(tiny_run):
    out, _, _ = tiny_run
    figures = {p.name for p in out.glob("**/*.png")}
    expected = {
        "training-paper.png",  # e_N during training, band over runs
        "training-balanced.png",
        "objectives.png",  # paper objective vs balanced
        "timing.png",  # computation time vs N
        "policy_error.png",
        "bellman_cost_gap.png",
        "closed_loop_cost.png",  # L vs cycles, policy vs ipopt with CI
        "closed_loop_tracking.png",  # tracking and control output per c
        "anytime_cycles.png",  # maximum recurrent cycles per step under budgets
    }
    assert expected <= figures, expected - figures
    report = (out / "report.md").read_text()
    links = re.findall(r"!\[[^]]*\]\(([^)]+)\)", report)
    assert expected <= {Path(link).name for link in links}
    assert all((out / link).exists() for link in links)


def test_run_json_records_commands_and_rerun_reuses_stages(tiny_run):
    out, cmd, _ = tiny_run
    run = json.loads((out / "run.json").read_text())
    assert set(run["stages"]) == {"dataset", "train-paper", "train-balanced", "verify", "bench"}
    assert all(s["finished"] and s["command"] and s["seconds"] >= 0 for s in run["stages"].values())
    assert run["profile"] == "tiny" and "torch" in run["versions"]
    again = subprocess.run(
        cmd[:3] + ["reproduce", "--profile", "tiny", "--out", str(out)], capture_output=True, text=True
    )
    assert again.returncode == 0
    assert again.stdout.count("reused") == 5, again.stdout


def test_training_curves_band_over_runs():
    log = [
        {"run": r, "iteration": it, "wall_s": it / 10, "e_N": {"5": e, "15": 2 * e}}
        for r, shift in ((0, 0.0), (1, 0.02))
        for it, e in ((10, 0.3 + shift), (20, 0.1 + shift))
    ]
    cur = training_curves(log)
    assert cur["runs"] == 2 and cur["iterations"] == [10, 20]
    five = cur["curves"][5]
    assert five["mean"] == pytest.approx([0.31, 0.11])
    assert five["lo"][0] < 0.31 < five["hi"][0]


def judged(verify, bench=None):
    """The claims rows, each cycle's ratio of the means recomputed as the closed-loop check writes it."""
    for c in verify["checks"]["closed_loop"]["cycles"]:
        c["ratio"] = c["L_policy_mean"] / c["L_mpc_mean"]
    return {r["claim"]: r for r in claim_rows({}, verify, bench)}


def test_claims_verdicts_follow_the_numbers():
    verify = {
        "checks": {
            "policy_error": {"horizons": [{"N": n, "e": 0.03 if n == 7 else 0.001} for n in range(1, 16)]},
            "closed_loop": {
                "cycles": [{"c": c, "L_policy_mean": 10.0 / c, "L_mpc_mean": 10.0 / c} for c in range(1, 16)]
            },
        }
    }
    rows = judged(verify, {"vs_ipopt": {"rmpc native": 4.0}})
    assert rows["e_N < 2% for all N >= 5 (verified policy)"]["verdict"] == "not held"
    assert "3.00% at N=7" in rows["e_N < 2% for all N >= 5 (verified policy)"]["measured"]
    assert rows["more recurrent cycles reduce the closed-loop cost L"]["verdict"] == "held"
    assert rows["RMPC over 5x faster than ipopt at N = c = 15"]["verdict"] == "not held"
    as_good = "the learned policy performs as well as ipopt for every horizon (closed-loop L)"
    assert rows[as_good]["verdict"] == "held" and "inside at every c" in rows[as_good]["measured"]
    # judged two-sided: 80% cheaper than 1-step MPC is not approximating it, nor is 6% costlier
    cycles = verify["checks"]["closed_loop"]["cycles"]
    cycles[0]["L_policy_mean"] = 0.2 * cycles[0]["L_mpc_mean"]
    better = judged(verify)[as_good]
    assert better["verdict"] == "not held"
    assert "largest deviation -80.00% at c=1 (policy cheaper)" in better["measured"]
    assert "outside at c=1 (-80.00%)" in better["measured"]
    cycles[0]["L_policy_mean"] = cycles[0]["L_mpc_mean"]
    cycles[9]["L_policy_mean"] = 1.06 * cycles[9]["L_mpc_mean"]
    worse = judged(verify)[as_good]
    assert worse["verdict"] == "not held" and "largest excess +6.00% at c=10" in worse["measured"]
    assert "(policy costlier)" in worse["measured"]
    cycles[9]["L_policy_mean"] = 0.96 * cycles[9]["L_mpc_mean"]  # inside the band: 4% either way
    assert judged(verify)[as_good]["verdict"] == "held"


def test_rti_and_fastest_exact_claims_follow_the_numbers():
    rti = {
        "N": 15, "rti_step_s": 300e-6, "rmpc_step_s": 20e-6, "rti_p99_s": 900e-6, "rmpc_p99_s": 40e-6,
        "rti_source": "the closed-loop step (Solver.solve)",
        "rti_steps": [{"source": "the closed-loop step (Solver.solve)", "median_s": 300e-6, "p99_s": 900e-6}],
        "speed_ratio": 15.0, "L_rti": 10.0, "L_rmpc": 10.3, "L_excess": 0.03, "threshold": 0.05,
        "faster": True, "within": True, "held": True,
    }  # fmt: skip
    fastest = {"solver": "acados (warm)", "median_s": 400e-6, "ratios": {"rmpc native": 40.0}}
    bench = {"vs_ipopt": {"rmpc native": 200.0}, "fastest_exact": fastest, "rti": rti}
    rows = {r["claim"]: r for r in claim_rows({}, {}, bench)}
    five = rows["RMPC over 5x faster than ipopt at N = c = 15"]
    assert five["verdict"] == "held" and "rmpc native: 200.0x" in five["measured"]
    assert "fastest exact solver at N = 15, acados (warm) 400.0 us: rmpc native: 40.0x" in five["measured"]
    row = rows[RTI_CLAIM]
    assert row["verdict"] == "held"
    assert "speed ratio RTI / RMPC 15.00x" in row["measured"] and "+3.00%" in row["measured"]
    rti.update(L_rmpc=10.6, L_excess=0.06, within=False, held=False)
    row = {r["claim"]: r for r in claim_rows({}, {}, bench)}[RTI_CLAIM]
    assert row["verdict"] == "not held" and "+6.00% (threshold 5%)" in row["measured"]
    bench["rti"] = None  # a bench run without the closed loop: the claim is there, not measured
    assert {r["claim"]: r for r in claim_rows({}, {}, bench)}[RTI_CLAIM]["verdict"] == "not measured"
    no_bench = {r["claim"]: r for r in claim_rows({}, {})}[RTI_CLAIM]  # no bench run at all: still a row
    assert no_bench["verdict"] == "not measured" and "no bench JSON" in no_bench["measured"]


def test_profiles_have_the_papers_sizes():
    paper = PROFILES[resolve("paper")]
    assert (paper.runs, paper.iterations, paper.initial_states, paper.steps) == (10, 10_000, 50, 200)
    assert paper.arch == "paper" and paper.time_limit is None


def test_readme_results_section_is_rewritten_between_markers(tiny_run, tmp_path):
    from harness.experiments.reproduce import readme_results

    out, _, _ = tiny_run
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\n<!-- results:start -->\nstale\n<!-- results:end -->\n\n## Next\n")
    readme_results(out / "report.md", readme)
    text = readme.read_text()
    assert "stale" not in text and text.endswith("## Next\n")
    assert "| claim | measured | verdict |" in text and "verify/closed_loop_cost.png" in text
    assert "| check | verdict | failing rows | what failed |" in text  # every verify check, not only claims
    readme_results(out / "report.md", readme)  # idempotent
    assert readme.read_text() == text


def test_report_only_rewrites_the_report_from_the_files_alone(tiny_run, tmp_path):
    """--report-only runs no stage and writes no run.json: the same claims and checks from the files."""
    out, cmd, _ = tiny_run
    run_json = (out / "run.json").read_text()
    before = (out / "report.md").read_text()
    (out / "report.md").unlink()
    readme = tmp_path / "README.md"
    readme.write_text("<!-- results:start -->\n<!-- results:end -->\n")
    again = subprocess.run(
        cmd[:3] + ["reproduce", "--report-only", "--out", str(out), "--readme", str(readme)],
        capture_output=True,
        text=True,
    )
    assert again.returncode == 0, again.stderr[-2000:]
    assert "nothing was run" in again.stdout and "reused" not in again.stdout
    assert (out / "run.json").read_text() == run_json
    after = (out / "report.md").read_text()
    summary = before.partition("<!-- summary:start -->")[2].partition("<!-- summary:end -->")[0]
    assert summary and summary in after and "not run (--report-only)" in after
    assert "## Every check of the verify stage (failures first)" in readme.read_text()
    wrong = subprocess.run(
        cmd[:3] + ["reproduce", "--report-only", "--profile", "paper", "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert wrong.returncode == 2 and "is a 'tiny' run, not 'paper'" in wrong.stderr
