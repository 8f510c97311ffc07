"""``harness suite``: the plan, phases that stop only what needs a failed stage, reuse, runs in parts,
the Dask path against a LocalCluster, and the quick profile end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.experiments.leaderboard import write_leaderboard
from harness.experiments.pipeline import Run, RunError
from harness.experiments.publish import publish
from harness.experiments.suite import POLICIES, PROFILES, dask_call, execute, plan


def fake_call(codes: dict[str, int], calls: list[str], the_plan):
    """A stage runner that writes each stage's output files and exits with ``codes[name]`` (0)."""

    def out_of(command) -> str:  # every stage writes to its own --out
        return command[list(command).index("--out") + 1]

    by_out = {out_of(s.stage.command): s.stage for s in the_plan.stages}

    def call(command) -> int:
        stage = by_out[out_of(command)]
        calls.append(stage.name)
        for path in stage.outputs:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("{}")
        return codes.get(stage.name, 0)

    return call


def test_plan_has_every_stage_of_every_problem_and_policy(tmp_path):
    p = PROFILES["quick"]
    the_plan = plan(p, tmp_path)
    names = [s.stage.name for s in the_plan.stages]
    assert len(names) == len(set(names))
    for spec in p.problems:
        assert f"dataset-{spec}" in names and f"timing-{spec}" in names
        for policy in POLICIES:
            assert {f"train-{spec}-{policy}", f"verify-{spec}-{policy}"} <= set(names)
    verify = next(s for s in the_plan.stages if s.stage.name == "verify-cartpole-stepmlp")
    assert verify.needs == ("dataset-cartpole", "train-cartpole-stepmlp")
    assert "stepmlp:" in " ".join(verify.stage.args) and verify.budget


def test_a_failed_training_stops_only_the_stages_that_need_it(tmp_path):
    the_plan = plan(PROFILES["quick"], tmp_path, problems=("double_integrator",))
    calls: list[str] = []
    run = Run(tmp_path, {"profile": "quick"}, carry=("problems", "policies", "failed"))
    failed = execute(
        run,
        the_plan,
        echo=lambda s: None,
        local=fake_call({"train-double_integrator-mlp": 2}, calls, the_plan),
    )
    assert set(failed) == {"train-double_integrator-mlp", "verify-double_integrator-mlp"}
    assert "verify-double_integrator-rmpc-paper" in calls and "verify-double_integrator-mlp" not in calls
    # the timing stage ran without the failed policy, and the record says so
    timing = json.loads((tmp_path / "run.json").read_text())["stages"]["timing-double_integrator"]["command"]
    assert "rmpc-paper.pt" in timing and "/mlp.pt" not in timing
    record = json.loads((tmp_path / "run.json").read_text())
    assert record["failed"]["verify-double_integrator-mlp"].startswith("needs train-double_integrator-mlp")
    assert record["stages"]["train-double_integrator-rmpc-paper"]["budget"]
    board = write_leaderboard(tmp_path).read_text()
    assert "exit code 2" in board and "needs train-double_integrator-mlp" in board


def test_a_rerun_reuses_finished_stages_and_runs_the_failed_ones(tmp_path):
    the_plan = plan(PROFILES["quick"], tmp_path, problems=("double_integrator",))
    first: list[str] = []
    run = Run(tmp_path, {"profile": "quick"}, carry=("problems", "policies", "failed"))
    execute(
        run,
        the_plan,
        echo=lambda s: None,
        local=fake_call({"train-double_integrator-mlp": 2}, first, the_plan),
    )
    again: list[str] = []
    run = Run(tmp_path, {"profile": "quick"}, carry=("problems", "policies", "failed"))
    failed = execute(run, the_plan, echo=lambda s: None, local=fake_call({}, again, the_plan))
    assert failed == {}
    # the timing stage's command now times the mlp too: another command, so it runs again
    assert set(again) == {
        "train-double_integrator-mlp",
        "verify-double_integrator-mlp",
        "timing-double_integrator",
    }
    assert json.loads((tmp_path / "run.json").read_text())["failed"] == {}


def test_a_run_in_parts_keeps_the_problems_of_earlier_parts(tmp_path):
    for spec in ("double_integrator", "cartpole"):
        the_plan = plan(PROFILES["quick"], tmp_path, problems=(spec,), policies=("rmpc-balanced",))
        run = Run(tmp_path, {"profile": "quick"}, carry=("problems", "policies", "failed"))
        execute(run, the_plan, echo=lambda s: None, local=fake_call({}, [], the_plan))
    record = json.loads((tmp_path / "run.json").read_text())
    assert record["problems"] == ["double_integrator", "cartpole"]
    assert "train-double_integrator-rmpc-balanced" in record["stages"]
    assert "train-cartpole-rmpc-balanced" in record["stages"]


@pytest.mark.parametrize(
    "args, message",
    [
        (["--problems", "nosuchproblem"], "nosuchproblem"),
        (["--policies", "rmpc-balanced,gpt"], "unknown policies gpt"),
        (["--policies", ","], "at least one"),
    ],
)
def test_bad_names_are_one_line_errors_with_exit_2(tmp_path, args, message):
    res = CliRunner().invoke(main, ["suite", "run", "--dry-run", "--out", str(tmp_path), *args])
    assert res.exit_code == 2, res.output
    assert message in res.output and len(res.output.strip().splitlines()) == 1


def test_dask_call_runs_a_command_on_the_cluster_and_returns_its_exit_code():
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        with dask_call(cluster.scheduler_address) as call:
            assert call([sys.executable, "-c", "raise SystemExit(3)"]) == 3
            assert call([sys.executable, "-c", "pass"]) == 0


def finished_tasks(dask_scheduler: Any) -> dict[str, int]:
    """Per task name (its key's prefix: the function's name), how many tasks the scheduler saw a worker
    finish: ``call`` is a stage command (:func:`dask_call`), the others are solves sent by a stage."""
    return {name: prefix.state_counts["memory"] for name, prefix in dask_scheduler.task_prefixes.items()}


@pytest.mark.slow
def test_tiny_suite_on_a_local_cluster(tmp_path):
    """The tiny profile with one policy and ``--scheduler``: the scheduler saw its training run (and no
    other stage command) finish as a task on a worker, and its dataset's and verify's solves too."""
    from distributed import Client, LocalCluster

    from harness.experiments.suite import cycles
    from harness.problems import get_problem

    out = tmp_path / "suite"
    tiny = PROFILES["tiny"]
    the_plan = plan(tiny, out, policies=("rmpc-balanced",))
    trainings = [s.stage.name for s in the_plan.stages if s.phase == "train"]
    (spec,) = tiny.problems
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        cmd = [sys.executable, "-m", "harness", "suite", "run", "--profile", "tiny", "--out", str(out)]
        cmd += ["--policies", "rmpc-balanced", "--scheduler", cluster.scheduler_address]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        with Client(cluster) as client:
            done = client.run_on_scheduler(finished_tasks)
    assert res.returncode in (0, 1), res.stderr[-2000:]
    record = json.loads((out / "run.json").read_text())
    assert {"dataset-double_integrator", "train-double_integrator-rmpc-balanced"} <= set(record["stages"])
    assert "--scheduler" in record["stages"]["dataset-double_integrator"]["command"]
    assert "--scheduler" in record["stages"]["verify-double_integrator-rmpc-balanced"]["command"]
    assert all(rec.get("finished") for rec in record["stages"].values()), record.get("failed")
    # each training run was one stage command on the cluster; the dataset, verify and timing stages ran
    # here (a stage command sent there too would count), their solves there (the MPC cache is empty)
    assert trainings == ["train-double_integrator-rmpc-balanced"]
    assert done.get("call") == len(trainings), done
    assert done.get("solve_part", 0) >= 1, done
    assert done.get("mpc_closed_loop") == tiny.initial_states * len(cycles(get_problem(spec))), done
    board = json.loads((out / "leaderboard.json").read_text())
    row, safe = board["problems"][0]["policies"]  # the double integrator has constraints: a safety row
    assert row["method"] == "rmpc-balanced" and "max_e_all" in row and "latency_s" in row
    assert safe["method"] == "rmpc-balanced-safe" and safe["safety_layer"] and "max_e_all" in safe


@pytest.mark.slow
def test_quick_profile_end_to_end(tmp_path):
    """The quick profile as a user runs it: every stage, a leaderboard whose numbers are in the files."""
    out = tmp_path / "suite"
    res = subprocess.run(
        [sys.executable, "-m", "harness", "suite", "run", "--profile", "quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert_a_finished_quick_run(out)


def assert_a_finished_quick_run(out: Path) -> None:
    """A ``suite run --profile quick`` in ``out`` that nothing stopped: every stage of its plan finished
    with an exit code it accepts, and the leaderboard has a row with numbers per problem x policy (the
    ones of the verify reports), a claims row per problem x RMPC policy, its figures, and every failing
    row listed as failing."""
    import math

    from harness.experiments.leaderboard import outcome
    from harness.experiments.suite import KIND, SAFE_ROWS, cycles, methods
    from harness.problems import get_problem

    quick = PROFILES["quick"]
    the_plan = plan(quick, out)
    record = json.loads((out / "run.json").read_text())
    assert record["failed"] == {}
    assert set(record["stages"]) == {s.stage.name for s in the_plan.stages}
    for s in the_plan.stages:
        rec = record["stages"][s.stage.name]
        assert rec.get("finished") and rec.get("returncode") in s.stage.ok_codes, (s.stage.name, rec)
    board = json.loads((out / "leaderboard.json").read_text())
    text = (out / "leaderboard.md").read_text()
    assert "## The paper's claims per problem" in text
    assert (out / "figures" / "errors.png").exists() and (out / "figures" / "cost_ratio.png").exists()
    failing = next((line for line in text.splitlines() if line.startswith("Failing: ")), "")
    assert [t["problem"] for t in board["problems"]] == list(quick.problems)
    rows = []
    for t in board["problems"]:
        pb = get_problem(t["problem"])
        assert [r["method"] for r in t["policies"]] == methods(pb, list(POLICIES))
        ipopt = [s for s in t["solvers"] if s["method"].startswith("ipopt")]
        assert ipopt and all(s["latency_s"] > 0 for s in ipopt), t["solvers"]
        for r in t["policies"]:
            rows.append((t["problem"], r["method"]))
            report = json.loads((out / t["problem"] / "verify" / r["method"] / "report.json").read_text())
            per_n = {h["N"]: h["e"] for h in report["checks"]["policy_error"]["horizons"]}
            ratios = {c["c"]: c["ratio"] for c in report["checks"]["closed_loop"]["cycles"]}
            assert sorted(per_n) == list(range(1, pb.N_max + 1)) and sorted(ratios) == cycles(pb)
            assert r["max_e_all"] == max(per_n.values())
            assert r["max_e_gated"] == max(e for n, e in per_n.items() if n >= 5)  # ERROR_FROM
            assert r["c_max"] == max(ratios) and r["L_ratio"] == ratios[r["c_max"]]
            assert all(math.isfinite(r[k]) for k in ("max_e_gated", "L_ratio", "train_s")), r
            assert r["iterations"] >= 1 and (r["method"] in SAFE_ROWS or r["latency_s"] > 0), r
            shown = markdown_row(text, f"### `{t['problem']}`", {"method": r["method"]})
            assert shown["status"] == r["status"] and shown["max e_N (N>=5)"] == f"{r['max_e_gated']:.2%}"
            listed = f"`{t['problem']}` {r['method']}: {r['status']}" in failing
            assert listed == (outcome(r) == "failing"), (r["status"], failing)
    assert rows == [(spec, m) for spec in quick.problems for m in methods(get_problem(spec), list(POLICIES))]
    rmpc = [(spec, policy) for spec in quick.problems for policy in POLICIES if KIND[policy] == "rmpc"]
    assert rmpc and [(c["problem"], c["policy"]) for c in board["claims"]] == rmpc
    for claim in board["claims"]:  # the e_N and L claims are measured on every row
        for head in ("e_N < 2% (N >= 5)", "L within 5% of MPC at every c"):
            assert claim[head].startswith(("held (", "not held (")), claim


def test_publish_ships_finished_balanced_runs_with_their_command(tmp_path):
    """publish copies each finished rmpc-balanced run (not the vehicle's, nor an unfinished or a
    stalled one)."""
    out, dest = tmp_path / "suite", tmp_path / "pretrained"
    dest.mkdir()
    the_plan = plan(PROFILES["quick"], out, policies=("rmpc-balanced",))
    run = Run(out, {"profile": "quick"}, carry=("problems", "policies", "failed"))
    execute(
        run, the_plan, echo=lambda s: None, local=fake_call({"train-cartpole-rmpc-balanced": 1}, [], the_plan)
    )
    for spec in PROFILES["quick"].problems:  # the fake wrote the checkpoint; the log is written here
        (out / spec / "train" / "rmpc-balanced.jsonl").write_text('{"iteration": 1}\n')
    shipped = publish(out, dest)
    assert shipped == [dest / "double_integrator-rmpc.pt"]  # cartpole's training stalled (exit 1)
    manifest = json.loads((dest / "suite-policies.json").read_text())
    assert set(manifest) == {"double_integrator"}
    assert manifest["double_integrator"]["command"].startswith("harness train --problem double_integrator")
    assert (dest / "double_integrator-rmpc.jsonl").read_text() == '{"iteration": 1}\n'


#: the claims' gates, as harness/checks/policy_error.py (MAX_ERROR, ERROR_FROM) and closed_loop.py
#: (MAX_COST_RATIO, two-sided) declare them: written out so the recomputation below does not take them
#: from the code whose output it checks
E_GATE, E_FROM, L_BAND = 0.02, 5, 0.05
#: problem/policy pairs of the committed run the recomputation covers; on them the wrong rules give
#: other answers: e_N at some N < 5 is over 2% on double_integrator's and chain's rmpc-balanced (their
#: max over N >= 5 is under it) and over the gated max on vehicle's; L is in the band at c_max but
#: not at every c on chain's rmpc-balanced and vehicle's rmpc-paper
RECOMPUTED = (
    ("double_integrator", "rmpc-balanced"),
    ("chain", "rmpc-balanced"),
    ("vehicle", "rmpc-paper"),
    ("vehicle", "rmpc-balanced"),
)
COMMITTED = Path(__file__).resolve().parents[1] / "reports" / "suite"


def recompute(report: dict[str, Any], e_from: int = E_FROM, band_at: str = "every c") -> dict[str, Any]:
    """One verify report's JSON, read here: the max e_N over N >= ``e_from``, the L ratio at the largest
    c, and the verdicts of the two claims (band ``|ratio - 1| <= L_BAND`` at every c, or at c_max)."""
    per_n = {h["N"]: h["e"] for h in report["checks"]["policy_error"]["horizons"]}
    ratios = {c["c"]: c["ratio"] for c in report["checks"]["closed_loop"]["cycles"]}
    max_e, c_max = max(e for n, e in per_n.items() if n >= e_from), max(ratios)
    judged = ratios if band_at == "every c" else {c_max: ratios[c_max]}
    outside = [c for c, ratio in judged.items() if abs(ratio - 1) > L_BAND]
    return {
        "max_e": max_e,
        "e_held": max_e < E_GATE,
        "c_max": c_max,
        "L_ratio": ratios[c_max],
        "band_held": not outside,
        "outside": f"{len(outside)} of {len(judged)} c outside" if outside else None,
    }


def markdown_row(text: str, heading: str, match: dict[str, str]) -> dict[str, str]:
    """The row of the first table after ``heading`` whose cells include ``match`` ({} when none)."""
    lines = text[text.index(heading) :].splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("| "))
    keys = [k.strip() for k in lines[first].strip("|").split("|")]
    for line in lines[first + 2 :]:
        if not line.startswith("|"):
            break
        row = dict(zip(keys, (c.strip() for c in line.strip("|").split("|")), strict=True))
        if all(row.get(k) == v for k, v in match.items()):
            return row
    return {}


def leaderboard_disagreements(
    suite: Path, rule: Callable[[dict[str, Any]], dict[str, Any]] = recompute
) -> list[str]:
    """Where ``suite``'s leaderboard.json and leaderboard.md differ from ``rule`` applied to its verify
    reports, for every pair of :data:`RECOMPUTED` (empty: they agree)."""
    board = json.loads((suite / "leaderboard.json").read_text())
    text = (suite / "leaderboard.md").read_text()
    found = []
    for problem, policy in RECOMPUTED:
        want = rule(json.loads((suite / problem / "verify" / policy / "report.json").read_text()))
        row = next(
            r
            for t in board["problems"]
            if t["problem"] == problem
            for r in t["policies"]
            if r["method"] == policy
        )
        table = markdown_row(text, f"### `{problem}`", {"method": policy})
        e_cell = f"{'held' if want['e_held'] else 'not held'} ({want['max_e']:.2%})"
        band = "held" if want["band_held"] else "not held"
        checks = [
            ("json max e_N (N>=5)", row.get("max_e_gated"), pytest.approx(want["max_e"], rel=1e-12)),
            ("json c_max", row.get("c_max"), want["c_max"]),
            ("json L ratio at c_max", row.get("L_ratio"), pytest.approx(want["L_ratio"], rel=1e-12)),
            ("md max e_N (N>=5)", table.get("max e_N (N>=5)"), f"{want['max_e']:.2%}"),
            (
                "md L ratio at c_max",
                (table.get("L ratio at c_max [95% CI]") or "").startswith(f"{want['L_ratio']:.4f} [")
                and table["L ratio at c_max [95% CI]"].endswith(f"(c={want['c_max']})"),
                True,
            ),
        ]
        json_claim = next(c for c in board["claims"] if (c["problem"], c["policy"]) == (problem, policy))
        md_claim = markdown_row(
            text, "## The paper's claims per problem", {"problem": problem, "policy": policy}
        )
        for where, claim in (("json", json_claim), ("md", md_claim)):
            cell = claim.get("L within 5% of MPC at every c") or ""
            checks += [
                (f"{where} e_N < 2% (N >= 5)", claim.get("e_N < 2% (N >= 5)"), e_cell),
                (f"{where} L within 5% of MPC at every c", cell.partition(" (")[0], band),
                (
                    f"{where} c outside the band",
                    want["outside"] in cell if want["outside"] else "outside" not in cell,
                    True,
                ),
            ]
        found += [
            f"{problem} {policy}: {what} is {got!r}, not {expected!r}"
            for what, got, expected in checks
            if got != expected
        ]
    return found


def test_the_committed_leaderboard_and_readme_block_are_what_the_run_files_give(tmp_path):
    """``harness suite report`` on a copy of the committed run gives the committed leaderboard.md,
    .json and README block: every number in them comes from the run's files. Being written by the code
    under test, they are also checked against e_N, L and the claims' verdicts recomputed here from the
    verify reports (a recomputation that the wrong rules, applied to the same reports, would fail)."""
    import shutil

    from harness.experiments.leaderboard import SUITE, readme_summary
    from harness.experiments.markers import markers

    root = Path(__file__).resolve().parents[1]
    committed = root / "reports" / "suite"
    copy = tmp_path / "reports" / "suite"
    shutil.copytree(committed, copy, ignore=shutil.ignore_patterns("*.png", "dataset", "*.pt"))
    board = write_leaderboard(copy)
    assert board.read_text() == (committed / "leaderboard.md").read_text()
    assert (copy / "leaderboard.json").read_text() == (committed / "leaderboard.json").read_text()
    readme = tmp_path / "README.md"
    text = (root / "README.md").read_text()
    start = markers(SUITE)[0]
    readme.write_text(text.replace(start, start + "\nstale line", 1))
    readme_summary(board, readme)
    assert readme.read_text() == text
    assert leaderboard_disagreements(committed) == []
    # the pairs tell the right rules from the wrong ones: each wrong rule disagrees with the board
    wrong_n = leaderboard_disagreements(committed, lambda r: recompute(r, e_from=1))
    assert any("max e_N" in d for d in wrong_n) and any("e_N < 2%" in d for d in wrong_n), wrong_n
    at_c_max = leaderboard_disagreements(committed, lambda r: recompute(r, band_at="c_max"))
    assert at_c_max and all("L within 5%" in d or "outside" in d for d in at_c_max), at_c_max


@pytest.mark.parametrize(
    "defect", ["table's max e_N over N >= 1", "claim's e_N over N >= 1", "band at c_max"]
)
def test_a_leaderboard_made_by_a_wrong_rule_fails_the_recomputation(tmp_path, monkeypatch, defect):
    """Positive control of :func:`leaderboard_disagreements`: the committed run's leaderboard written
    again with a planted defect (the table's or the claim's max e_N over every N, or the L band judged
    at c_max only) disagrees with the recomputation from its verify reports, where the defect is."""
    import shutil

    from harness.experiments import claims, leaderboard

    copy = tmp_path / "suite"
    shutil.copytree(COMMITTED, copy, ignore=shutil.ignore_patterns("*.png", "dataset", "*.pt", "*.npz"))
    for plot in ("plot_errors", "plot_ratios", "plot_scaling"):  # figures are not what is checked
        monkeypatch.setattr(leaderboard, plot, lambda *args: None)
    if defect == "table's max e_N over N >= 1":
        numbers = leaderboard.verify_numbers

        def every_n(verify, checks):
            row = numbers(verify, checks)
            return row | {"max_e_gated": row["max_e_all"]}

        monkeypatch.setattr(leaderboard, "verify_numbers", every_n)
        where = ("max e_N (N>=5)",)
    elif defect == "claim's e_N over N >= 1":
        judge_e = claims.policy_error
        monkeypatch.setattr(claims, "policy_error", lambda per_n, m, n_from, who: judge_e(per_n, m, 1, who))
        where = ("e_N < 2% (N >= 5)",)
    else:
        judge_l = claims.as_well_as_mpc
        monkeypatch.setattr(claims, "as_well_as_mpc", lambda d, m: judge_l({max(d): d[max(d)]}, m))
        where = ("L within 5% of MPC at every c", "c outside the band")
    write_leaderboard(copy)
    found = leaderboard_disagreements(copy)
    assert found, defect
    assert all(any(w in d for w in where) for d in found), found


@pytest.mark.parametrize(
    "damage, expected",
    [
        ("vehicle/verify/mlp/report.json=[]", "damaged verify report"),
        ("vehicle/verify/mlp/report.json={}", "damaged verify report"),
        ('vehicle/verify/mlp/report.json={"checks": []}', "damaged verify report"),
        ("vehicle/verify/mlp/report.json={", "damaged verify report"),
        ("vehicle/train/mlp.jsonl={", "damaged training log"),
        ("vehicle/train/mlp.jsonl=[]", "damaged training log"),
        ("vehicle/timing/benchmarks/latency.json={", "Not timed: every row: "),
        ("vehicle/timing/benchmarks/latency.json=[]", "is not a pytest-benchmark JSON"),
    ],
)
def test_a_damaged_run_file_is_a_row_that_says_so_not_a_traceback(tmp_path, damage, expected):
    """Every file the leaderboard reads is checked: a damaged one shows in its row, never as a pass."""
    import shutil

    committed = Path(__file__).resolve().parents[1] / "reports" / "suite"
    copy = tmp_path / "suite"
    shutil.copytree(committed, copy, ignore=shutil.ignore_patterns("*.png", "dataset", "*.pt", "*.npz"))
    name, _, text = damage.partition("=")
    (copy / name).write_text(text)
    board = write_leaderboard(copy)
    data = json.loads((copy / "leaderboard.json").read_text())
    vehicle = next(t for t in data["problems"] if t["problem"] == "vehicle")
    row = next(r for r in vehicle["policies"] if r["method"] == "mlp")  # passes every gate when intact
    assert expected in board.read_text()
    if "verify" in name:  # never a pass; a damaged log or timing file costs its columns only
        assert row["status"].startswith("damaged verify report")
    assert vehicle["n_x"] == 4


def test_publish_creates_a_missing_destination(tmp_path):
    out, dest = tmp_path / "suite", tmp_path / "new" / "pretrained"
    the_plan = plan(PROFILES["tiny"], out, policies=("rmpc-balanced",))
    run = Run(out, {"profile": "tiny"}, carry=("problems", "policies", "failed"))
    execute(run, the_plan, echo=lambda s: None, local=fake_call({}, [], the_plan))
    (out / "double_integrator" / "train" / "rmpc-balanced.jsonl").write_text('{"iteration": 1}\n')
    assert publish(out, dest) == [dest / "double_integrator-rmpc.pt"]


def test_every_experiment_names_its_profiles_by_the_same_sizes():
    """``--profile quick`` means one size for reproduce and for the suite: both define exactly the
    shared levels, and reproduce's ``paper`` is its full profile."""
    from harness.experiments import profiles
    from harness.experiments.reproduce import PROFILES as REPRODUCE

    assert set(REPRODUCE) == set(PROFILES) == set(profiles.LEVELS)
    assert REPRODUCE[profiles.resolve("paper")].arch == "paper"
    assert all(p.name == name for table in (REPRODUCE, PROFILES) for name, p in table.items())


def test_the_full_profile_trains_with_a_shipped_recipe_and_adds_safety_rows(tmp_path, monkeypatch):
    """A family with a shipped recipe trains with it (its warm start on a training dataset of its own,
    never the held-out one), one without trains with the suite's options; a problem with path
    constraints gets a verify of the policy behind the safety layer."""
    from harness.policies import recipes

    folder = tmp_path / "recipes"
    folder.mkdir()
    (folder / "cartpole-rmpc-balanced.toml").write_text(
        'problem = "cartpole"\nfamily = "rmpc-balanced"\n[train]\narch = "small"\nlr = 0.001\n'
        "iterations = 4000\nimitation-iterations = 1000\n[imitation]\nsamples = 400\nseed = 11\n"
        'horizons = "1-20"\n'
    )
    monkeypatch.setattr(recipes, "RECIPES", folder)
    out = tmp_path / "suite"
    the_plan = plan(
        PROFILES["full"], out, problems=("cartpole", "double_integrator"), policies=("rmpc-balanced", "mlp")
    )
    stages = {s.stage.name: s for s in the_plan.stages}
    train = stages["train-cartpole-rmpc-balanced"]
    args = train.stage.args
    assert args[args.index("--recipe") + 1] == "cartpole-rmpc-balanced" and "--lr" not in args
    data = Path(args[args.index("--imitation-dataset") + 1])
    assert (
        data == out.absolute() / "cartpole" / "train-dataset" != Path(args[args.index("--eval-dataset") + 1])
    )
    assert folder / "cartpole-rmpc-balanced.toml" in train.stage.inputs  # a changed recipe trains again
    build = stages["dataset-train-cartpole"]
    assert build.stage.args[:1] == ["build-dataset"] and "dataset-train-cartpole" in train.needs
    for flag, value in (("--samples", "400"), ("--seed", "11"), ("--horizons", "1-20")):
        assert build.stage.args[build.stage.args.index(flag) + 1] == value
    mlp = stages["train-cartpole-mlp"].stage.args
    assert "--recipe" not in mlp and mlp[mlp.index("--lr") + 1] == "1e-2"
    # a recipe trains within the trial time it was found under, the suite's own options in 3 minutes
    assert args[args.index("--time-limit") + 1] == "10m" and mlp[mlp.index("--time-limit") + 1] == "3m"
    assert "train-double_integrator-rmpc-balanced" in stages  # no recipe there: the suite's options
    assert (
        "verify-double_integrator-rmpc-balanced-safe" in stages
        and "verify-cartpole-rmpc-balanced-safe" not in stages
    )
    safe = stages["verify-double_integrator-rmpc-balanced-safe"].stage.args
    assert safe[safe.index("--policy") + 1].startswith("filter:rmpc:")
    assert stages["train-cartpole-rmpc-balanced"].stage.ok_codes == (0, 1)  # a stalled run is verified


def test_recipes_of_one_problem_that_disagree_on_their_warm_start_data_are_refused(tmp_path, monkeypatch):
    """A problem has one warm-start training dataset: a second recipe asking for another is an error,
    not silently trained on the first one's data."""
    from harness.policies import recipes

    folder = tmp_path / "recipes"
    folder.mkdir()
    for family, samples in (("rmpc-balanced", 400), ("stepmlp", 400), ("mlp", 800)):
        (folder / f"cartpole-{family}.toml").write_text(
            f'problem = "cartpole"\nfamily = "{family}"\n[train]\nimitation-iterations = 10\n'
            f"[imitation]\nsamples = {samples}\n"
        )
    monkeypatch.setattr(recipes, "RECIPES", folder)
    shared = plan(
        PROFILES["full"], tmp_path / "a", problems=("cartpole",), policies=("rmpc-balanced", "stepmlp")
    )
    assert sum(s.stage.name == "dataset-train-cartpole" for s in shared.stages) == 1
    with pytest.raises(RunError, match="different warm-start datasets"):
        plan(PROFILES["full"], tmp_path / "b", problems=("cartpole",), policies=("rmpc-balanced", "mlp"))


def test_a_failed_training_drops_its_safety_row_from_the_timing_too(tmp_path):
    the_plan = plan(
        PROFILES["quick"], tmp_path, problems=("double_integrator",), policies=("rmpc-balanced", "mlp")
    )
    timing = next(s for s in the_plan.stages if s.stage.name == "timing-double_integrator")
    policies = [a for a in timing.stage.args if a.startswith("double_integrator=")]
    assert [p.partition("=")[2].partition(":")[0] for p in policies] == ["rmpc", "mlp", "filter"]
    ckpt = tmp_path.absolute() / "double_integrator" / "train" / "rmpc-balanced.pt"
    assert timing.stage.inputs.count(ckpt) == 1
    left = timing.without({"train-double_integrator-rmpc-balanced": "failed (exit 2)"})
    assert [a for a in left.args if a.startswith("double_integrator=")] == [policies[1]]
    assert ckpt not in left.inputs
