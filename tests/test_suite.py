"""``harness suite``: the plan, phases that stop only what needs a failed stage, reuse, runs in parts,
the Dask path against a LocalCluster, and the quick profile end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.experiments.leaderboard import write_leaderboard
from harness.experiments.pipeline import Run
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


@pytest.mark.slow
def test_tiny_suite_on_a_local_cluster(tmp_path):
    """The tiny profile with one policy, its training on a LocalCluster and its solves sent there."""
    from distributed import LocalCluster

    out = tmp_path / "suite"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        cmd = [sys.executable, "-m", "harness", "suite", "run", "--profile", "tiny", "--out", str(out)]
        cmd += ["--policies", "rmpc-balanced", "--scheduler", cluster.scheduler_address]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode in (0, 1), res.stderr[-2000:]
    record = json.loads((out / "run.json").read_text())
    assert {"dataset-double_integrator", "train-double_integrator-rmpc-balanced"} <= set(record["stages"])
    assert "--scheduler" in record["stages"]["dataset-double_integrator"]["command"]
    assert all(rec.get("finished") for rec in record["stages"].values()), record.get("failed")
    board = json.loads((out / "leaderboard.json").read_text())
    (row,) = board["problems"][0]["policies"]
    assert row["method"] == "rmpc-balanced" and "max_e_all" in row and "latency_s" in row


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
    assert res.returncode in (0, 1), res.stderr[-2000:]
    board = json.loads((out / "leaderboard.json").read_text())
    assert [t["problem"] for t in board["problems"]] == list(PROFILES["quick"].problems)
    for t in board["problems"]:
        methods = {r["method"] for r in t["policies"]}
        assert methods == set(POLICIES)
        assert any(s["method"].startswith("ipopt") for s in t["solvers"])
        for r in t["policies"]:
            report = json.loads((out / t["problem"] / "verify" / r["method"] / "report.json").read_text())
            per_n = {h["N"]: h["e"] for h in report["checks"]["policy_error"]["horizons"]}
            assert r["max_e_all"] == max(per_n.values())
    text = (out / "leaderboard.md").read_text()
    assert "## The paper's claims per problem" in text and (out / "figures" / "errors.png").exists()
    # failing policies are listed as failing (the quick profile's 12-second runs fail the gates)
    failing = [r for t in board["problems"] for r in t["policies"] if r["status"] != "passed"]
    assert all(f"{r['method']}: {r['status']}" in text for r in failing)
    if res.returncode == 1:
        assert json.loads((out / "run.json").read_text())["failed"]
    assert Path(out / "run.json").exists()


def test_publish_ships_finished_balanced_runs_with_their_command(tmp_path):
    """publish copies each finished rmpc-balanced run (not the vehicle's, nor an unfinished one)."""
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
    assert shipped == [dest / "double_integrator-rmpc.pt"]  # cartpole's training failed
    manifest = json.loads((dest / "suite-policies.json").read_text())
    assert set(manifest) == {"double_integrator"}
    assert manifest["double_integrator"]["command"].startswith("harness train --problem double_integrator")
    assert (dest / "double_integrator-rmpc.jsonl").read_text() == '{"iteration": 1}\n'


def test_the_committed_leaderboard_and_readme_block_are_what_the_run_files_give(tmp_path):
    """``harness suite report`` on a copy of the committed run gives the committed leaderboard.md,
    .json and README block: every number in them comes from the run's files."""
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
