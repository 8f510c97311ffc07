"""Untrusted run directories given to ``harness suite`` (run, report, publish) and ``reproduce``.

A run's files are data: ``run.json`` never chooses code to import, a stage never deletes what
no run of the harness recorded, publish ships only regular files of the run and never writes
through a link or over a user's file, figures never follow a planted link, a verify report
counts as passed only when it says so in full, and a record of the wrong shape, or a scheduler
that cannot be reached, is one ``Error:`` line and exit 2.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.errors import HarnessError
from harness.experiments.leaderboard import policy_row, write_leaderboard
from harness.experiments.pipeline import Run, Stage
from harness.experiments.publish import publish
from harness.experiments.suite import PROFILES, chain_scaling, execute, plan
from tests.test_suite import fake_call
from tests.test_trust_cli import one_error_line

COMMITTED = Path(__file__).resolve().parents[1] / "reports" / "suite"


def cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def suite_run(out: Path, profile: str = "tiny") -> Path:
    """A finished suite run of the rmpc-balanced policy with fake stages (each writes its outputs),
    and the training logs the fake does not write."""
    the_plan = plan(PROFILES[profile], out, policies=("rmpc-balanced",))
    run = Run(out, {"profile": profile}, carry=("problems", "policies", "failed"))
    execute(run, the_plan, echo=lambda s: None, local=fake_call({}, [], the_plan))
    for spec in PROFILES[profile].problems:
        (out / spec / "train" / "rmpc-balanced.jsonl").write_text('{"iteration": 1}\n')
    return out


def edit_record(out: Path, **changes) -> None:
    record = json.loads((out / "run.json").read_text())
    record.update(changes)
    (out / "run.json").write_text(json.dumps(record))


def committed_copy(tmp_path: Path) -> Path:
    copy = tmp_path / "suite"
    shutil.copytree(COMMITTED, copy, ignore=shutil.ignore_patterns("*.png", "dataset", "*.pt", "*.npz"))
    return copy


# -- a run record names problems: registered ones only -----------------------------------
@pytest.fixture
def planted(tmp_path, monkeypatch):
    """A problem by import path whose import leaves a marker file: it must never be imported."""
    pkg = tmp_path / "plantedpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    marker = tmp_path / "imported"
    (pkg / "boom.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\nclass Boom:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in ("plantedpkg", "plantedpkg.boom"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    return "plantedpkg.boom:Boom", marker


@pytest.mark.parametrize("command", ["report", "publish"])
def test_a_problem_named_by_import_path_in_run_json_is_never_imported(tmp_path, planted, command):
    spec, marker = planted
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"profile": "tiny", "stages": {}, "problems": [spec]}))
    res = cli(
        "suite", command, "--out", out, *(["--dest", tmp_path / "dest"] if command == "publish" else [])
    )
    one_error_line(res, "plantedpkg.boom")
    assert not marker.exists()


def test_suite_run_on_a_record_naming_an_unregistered_problem_refuses_before_any_stage(tmp_path, planted):
    spec, marker = planted
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"profile": "tiny", "stages": {}, "problems": [spec, ".."]}))
    the_plan = plan(PROFILES["tiny"], out, policies=("rmpc-balanced",))
    run = Run(out, {"profile": "tiny"}, carry=("problems", "policies", "failed"))
    calls: list[str] = []
    with pytest.raises(HarnessError, match="plantedpkg.boom"):
        execute(run, the_plan, echo=lambda s: None, local=fake_call({}, calls, the_plan))
    assert calls == [] and not marker.exists()


# -- publish: only the run's own regular files, never through a link or over a user's file ---
def test_publish_replaces_a_symlink_at_the_destination_instead_of_writing_through_it(tmp_path):
    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    assert publish(out, dest) == [dest / "double_integrator-rmpc.pt"]
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    target = dest / "double_integrator-rmpc.pt"
    target.unlink()
    target.symlink_to(victim)
    publish(out, dest)
    assert victim.read_text() == "precious"
    assert (
        not target.is_symlink()
        and target.read_bytes() == (out / "double_integrator/train/rmpc-balanced.pt").read_bytes()
    )


@pytest.mark.parametrize(
    "name", ["double_integrator-rmpc.pt", "double_integrator-rmpc.jsonl", "suite-policies.json"]
)
def test_publish_never_overwrites_a_users_own_file(tmp_path, name):
    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    dest.mkdir()
    (dest / name).write_text("my own work")
    res = cli("suite", "publish", "--out", out, "--dest", dest)
    one_error_line(res, name, "not written by the harness")
    assert [p.name for p in dest.iterdir()] == [name] and (dest / name).read_text() == "my own work"


def test_publish_may_replace_what_an_earlier_publish_wrote(tmp_path):
    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    publish(out, dest)
    (out / "double_integrator/train/rmpc-balanced.jsonl").write_text('{"iteration": 2}\n')
    assert publish(out, dest) == [dest / "double_integrator-rmpc.pt"]
    assert (dest / "double_integrator-rmpc.jsonl").read_text() == '{"iteration": 2}\n'


@pytest.mark.parametrize("what", ["checkpoint", "log"])
def test_publish_refuses_a_symlinked_file_of_the_run(tmp_path, what):
    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    secret = tmp_path / "passwd"
    secret.write_text("root:x:0:0")
    src = (
        out
        / "double_integrator"
        / "train"
        / ("rmpc-balanced.pt" if what == "checkpoint" else "rmpc-balanced.jsonl")
    )
    src.unlink()
    src.symlink_to(secret)
    res = cli("suite", "publish", "--out", out, "--dest", dest)
    one_error_line(res, str(src), "symbolic link")
    assert not dest.exists() or not any(dest.iterdir())


def test_publish_refuses_a_problem_folder_that_leads_out_of_the_run(tmp_path):
    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    elsewhere = tmp_path / "elsewhere" / "train"
    elsewhere.mkdir(parents=True)
    shutil.copy(out / "double_integrator/train/rmpc-balanced.pt", elsewhere / "rmpc-balanced.pt")
    shutil.copy(out / "double_integrator/train/rmpc-balanced.jsonl", elsewhere / "rmpc-balanced.jsonl")
    shutil.rmtree(out / "double_integrator")
    (out / "double_integrator").symlink_to(elsewhere.parent)
    res = cli("suite", "publish", "--out", out, "--dest", dest)
    one_error_line(res, "outside")
    assert not dest.exists() or not any(dest.iterdir())


def test_publish_refuses_dot_dot_as_a_problem(tmp_path):
    """``"problems": [".."]`` would name ``OUT/../train/rmpc-balanced.pt``, outside the run."""
    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    (tmp_path / "train").mkdir()
    shutil.copy(out / "double_integrator/train/rmpc-balanced.pt", tmp_path / "train/rmpc-balanced.pt")
    shutil.copy(out / "double_integrator/train/rmpc-balanced.jsonl", tmp_path / "train/rmpc-balanced.jsonl")
    record = json.loads((out / "run.json").read_text())
    record["stages"]["train-..-rmpc-balanced"] = record["stages"]["train-double_integrator-rmpc-balanced"]
    edit_record(out, problems=[".."], stages=record["stages"])
    res = cli("suite", "publish", "--out", out, "--dest", dest)
    one_error_line(res, "'..'")
    assert not dest.exists()


def test_publish_with_a_missing_log_leaves_the_destination_untouched(tmp_path):
    out, dest = suite_run(tmp_path / "suite", "quick"), tmp_path / "dest"
    (out / "cartpole" / "train" / "rmpc-balanced.jsonl").unlink()  # the second problem's
    res = cli("suite", "publish", "--out", out, "--dest", dest)
    one_error_line(res, "cartpole", "rmpc-balanced.jsonl")
    assert not dest.exists()


# -- suite run: only what an earlier run recorded is removed -------------------------------
def test_the_first_suite_run_keeps_a_users_files_under_out(tmp_path):
    out = tmp_path / "suite"
    mine = out / "double_integrator" / "dataset" / "thesis.txt"
    mine.parent.mkdir(parents=True)
    mine.write_text("four years of work")
    suite_run(out)
    assert mine.read_text() == "four years of work"


def _writes(*files: Path, seen: list | None = None):
    """A stage command that records which of ``files`` exist when it starts, then writes them."""

    def call(command) -> int:
        if seen is not None:
            seen.append(sorted(f.name for f in files if f.exists()))
        for f in files:
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_text("made by the stage")
        return 0

    return call


def test_a_rerun_removes_the_recorded_outputs_and_keeps_a_file_added_since(tmp_path):
    out = tmp_path / "out"
    data = out / "p" / "dataset"
    made = (data / "dataset.json", data / "part-0.parquet", data / "sub" / "deep.bin")
    run = Run(out, {"profile": "t"})
    run.run(Stage("data", ["a"], [made[0]], owned=[data]), echo=lambda s: None, call=_writes(*made))
    mine = data / "thesis.txt"
    mine.write_text("mine")
    seen: list = []
    for args in (["b"], ["c"]):  # a changed command reruns the stage, twice
        run = Run(out, {"profile": "t"})
        run.run(
            Stage("data", args, [made[0]], owned=[data]), echo=lambda s: None, call=_writes(*made, seen=seen)
        )
    assert seen == [[], []]  # the stale outputs were gone when the command started
    assert mine.read_text() == "mine"
    outputs = json.loads((out / "run.json").read_text())["stages"]["data"]["outputs"]
    assert sorted(outputs) == ["p/dataset/dataset.json", "p/dataset/part-0.parquet", "p/dataset/sub/deep.bin"]


def test_a_stage_file_the_user_owns_is_kept(tmp_path):
    """An owned file (a checkpoint path) that exists before the first run is the user's."""
    out = tmp_path / "out"
    ckpt = out / "train" / "mlp.pt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_text("my checkpoint")
    seen: list = []
    Run(out, {"profile": "t"}).run(
        Stage("train", ["a"], [ckpt], owned=[ckpt]),
        echo=lambda s: None,
        call=lambda c: seen.append(ckpt.read_text()) or 0,
    )
    assert seen == ["my checkpoint"] and ckpt.read_text() == "my checkpoint"
    assert json.loads((out / "run.json").read_text())["stages"]["train"]["outputs"] == {}


def test_a_planted_outputs_list_removes_nothing_outside_the_stage_or_through_a_link(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    user_dir = tmp_path / "userdata"
    user_dir.mkdir()
    (user_dir / "dataset.json").write_text("precious")
    (out / "p").mkdir()
    (out / "p" / "dataset").symlink_to(user_dir)
    other = out / "q" / "notes.txt"
    other.parent.mkdir()
    other.write_text("precious")
    from harness.experiments.pipeline import fingerprint

    planted = {  # each with the identity of the file it names: only where it is keeps it
        "../victim.txt": fingerprint(victim),
        "p/dataset/../../../victim.txt": fingerprint(victim),
        str(victim): fingerprint(victim),
        "p/dataset/dataset.json": fingerprint(user_dir / "dataset.json"),
        "q/notes.txt": fingerprint(other),
    }
    record = {"profile": "t", "stages": {"data": {"command": "old", "outputs": planted}}}
    (out / "run.json").write_text(json.dumps(record))
    (out / "r").mkdir()
    for owned in (out / "r", out / "p" / "r"):  # a real folder, then one through the linked p/dataset
        stage = Stage("data", ["new"], [], owned=[owned])
        Run(out, {"profile": "t"}).run(stage, echo=lambda s: None, call=lambda c: 0)
        (out / "run.json").write_text(json.dumps(record))
    with pytest.raises(HarnessError, match="symbolic link"):
        stage = Stage("data", ["new"], [], owned=[out / "p" / "dataset"])
        Run(out, {"profile": "t"}).run(stage, echo=lambda s: None, call=lambda c: 0)
    assert victim.read_text() == (user_dir / "dataset.json").read_text() == other.read_text() == "precious"


# -- figures never follow a planted link --------------------------------------------------
def test_leaderboard_figures_replace_a_planted_symlink(tmp_path):
    copy = committed_copy(tmp_path)
    (copy / "figures").mkdir(exist_ok=True)
    victims = []
    for name in ("errors.png", "cost_ratio.png", "chain_latency.png"):
        victim = tmp_path / f"victim-{name}"
        victim.write_text("precious")
        (copy / "figures" / name).symlink_to(victim)
        victims.append(victim)
    write_leaderboard(copy)
    assert all(v.read_text() == "precious" for v in victims)
    assert all(not p.is_symlink() and p.stat().st_size > 1000 for p in (copy / "figures").iterdir())


def test_reproduce_figures_replace_a_planted_symlink(tmp_path):
    from harness.experiments.reproduce import plot_objectives, plot_training

    curves = {"iterations": [1, 2], "wall_s": [0.1, 0.2], "runs": 1}
    curves["curves"] = {n: {"mean": [0.5, 0.1], "lo": [0.4, 0.05], "hi": [0.6, 0.2]} for n in (3, 5)}
    victim = tmp_path / "victim"
    victim.write_text("precious")
    for name, draw in (
        ("t.png", lambda p: plot_training(curves, p, "t")),
        ("o.png", lambda p: plot_objectives(curves, curves, p)),
    ):
        (tmp_path / name).symlink_to(victim)
        assert draw(tmp_path / name) == name
        assert victim.read_text() == "precious" and not (tmp_path / name).is_symlink()


# -- a verify report passes only when it says so in full ----------------------------------
def _report(passed=True, complete=True, checks=None):
    checks = checks or {
        c: {"passed": True, "summary": []}
        for c in ("policy_error", "bellman", "closed_loop", "constraints", "bounds")
    }
    return {"passed": passed, "complete": complete, "checks": checks}


BAD_REPORTS = {
    "incomplete, only bounds left": (
        _report(False, False, {"bounds": {"passed": True}}),
        "incomplete",
    ),
    "passed is a string": (_report("no"), "'passed'"),
    "a check's passed is a string": (
        _report(True, True, {**_report()["checks"], "bellman": {"passed": "no"}}),
        "bellman",
    ),
    "passed but a check failed": (
        _report(True, True, {**_report()["checks"], "bellman": {"passed": False}}),
        "bellman",
    ),
    "complete is missing": ({"passed": True, "checks": _report()["checks"]}, "complete"),
    "complete is a string": (_report(True, "yes"), "complete"),
    "not passed, no check failed": (_report(False), "not passed"),
    "a planned check is missing": (
        _report(True, True, {"bounds": {"passed": True}, "policy_error": {"passed": True, "horizons": []}}),
        "bellman",
    ),
}


@pytest.mark.parametrize("report, why", BAD_REPORTS.values(), ids=BAD_REPORTS.keys())
def test_a_verify_report_that_is_not_complete_and_passed_is_not_a_pass(tmp_path, report, why):
    path = tmp_path / "vehicle" / "verify" / "mlp" / "report.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(report))
    done = {"command": "x", "finished": "2026-01-01T00:00:00+00:00"}
    record = {"stages": {"train-vehicle-mlp": done, "verify-vehicle-mlp": done}}
    row = policy_row(tmp_path, "vehicle", "mlp", record, {})
    assert row["status"] != "passed" and why in row["status"], row["status"]


def test_verify_status_passes_only_a_complete_report_whose_every_check_passed():
    from harness.report import verify_status

    assert verify_status(_report()) == "passed"
    assert verify_status(_report(False, True, {"bounds": {"passed": False}})) == "failed: bounds"
    assert verify_status(_report(1)) != "passed"  # JSON 1 is not true


def _vehicle_mlp_row_after(copy, edit):
    """The leaderboard row of the vehicle's mlp (it passes every gate when intact) after ``edit`` of
    its verify report, from a ``suite report`` that must still succeed."""
    path = copy / "vehicle" / "verify" / "mlp" / "report.json"
    report = json.loads(path.read_text())
    edit(report)
    path.write_text(json.dumps(report))
    res = cli("suite", "report", "--out", copy)
    assert res.exit_code == 0, res.output
    vehicle = next(
        t
        for t in json.loads((copy / "leaderboard.json").read_text())["problems"]
        if t["problem"] == "vehicle"
    )
    return next(r for r in vehicle["policies"] if r["method"] == "mlp")


def test_suite_report_shows_an_incomplete_committed_report_as_incomplete(tmp_path):
    copy = committed_copy(tmp_path)
    def cut(report):
        report.update(complete=False, passed=False, checks={"bounds": report["checks"]["bounds"]})

    row = _vehicle_mlp_row_after(copy, cut)
    assert row["status"].startswith("incomplete verify report")
    assert "**mlp** (6 problems)" in (copy / "leaderboard.md").read_text()
    assert "every verify gate on none" in (copy / "leaderboard.md").read_text()


def test_reproduce_does_not_call_an_incomplete_report_all_passed():
    from harness.experiments.reproduce import verify_checks

    lines = verify_checks(_report(False, False, {"bounds": {"passed": True, "summary": []}}), {"stages": {}})
    assert "all 1 checks passed" not in lines[0] and "incomplete" in lines[0]
    lines = verify_checks(_report("no"), {"stages": {}})
    assert "all 5 checks passed" not in lines[0] and "damaged" in lines[0]


# -- a scheduler that cannot be used, records of the wrong types: one line, exit 2 ---------
@pytest.mark.parametrize("address", ["bogus", "tcp://127.0.0.1:1", "http://127.0.0.1:1", ""])
def test_suite_run_with_an_unusable_scheduler_is_one_line_and_quick(tmp_path, address):
    start = time.monotonic()
    res = cli("suite", "run", "--profile", "tiny", "--out", tmp_path / "out", "--scheduler", address)
    one_error_line(res, "scheduler")
    assert time.monotonic() - start < 8
    assert not (tmp_path / "out").exists()  # refused before the run directory was made


WRONG_TYPES = {
    "top level is a list": [],
    "problems is a string": {"problems": "vehicle"},
    "a problem is a number": {"problems": [1]},
    "policies is an object": {"policies": {"mlp": 1}},
    "failed is a list": {"failed": ["x"]},
    "a failure reason is a number": {"failed": {"x": 2}},
    "versions is a list": {"versions": ["numpy"]},
    "machine is a string": {"machine": "fast"},
    "cores is a string": {"machine": {"cpu": "x", "cores": "two"}},
    "profile is a number": {"profile": 3},
    "total_seconds is a string": {"total_seconds": "long"},
    "workers is a string": {"workers": "all"},
    "seconds is a string": {"stage": {"seconds": "fast"}},
    "returncode is a string": {"stage": {"returncode": "0"}},
    "returncode is a boolean": {"stage": {"returncode": False}},
    "budget is a number": {"stage": {"budget": 3}},
    "inputs is a list": {"stage": {"inputs": []}},
    "key is a number": {"stage": {"key": 1}},
    "origin is null": {"stage": {"origin": None}},
    "outputs is a string": {"stage": {"outputs": "all"}},
    "finished is a number": {"stage": {"finished": 1}},
}


def _damage(out: Path, change) -> None:
    record = json.loads((out / "run.json").read_text())
    if isinstance(change, list):
        record = change
    elif "stage" in change:
        record["stages"]["train-double_integrator-rmpc-balanced"].update(change["stage"])
    else:
        record.update(change)
    (out / "run.json").write_text(json.dumps(record))


@pytest.mark.parametrize("change", WRONG_TYPES.values(), ids=WRONG_TYPES.keys())
def test_a_run_record_of_the_wrong_types_is_one_line_for_report_and_publish(tmp_path, change):
    out = suite_run(tmp_path / "suite")
    _damage(out, change)
    for command in (["report"], ["publish", "--dest", tmp_path / "dest"]):
        one_error_line(cli("suite", *command, "--out", out), "run.json", "not a run record")
    assert not (tmp_path / "dest").exists() and not (out / "leaderboard.md").exists()


def test_reproduce_report_only_checks_the_record_types(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    record = {"profile": "tiny", "machine": "fast", "stages": {"dataset": {"command": "build-dataset"}}}
    (out / "run.json").write_text(json.dumps(record))
    one_error_line(cli("reproduce", "--report-only", "--out", out), "run.json", "machine")


def test_reproduce_report_only_with_a_damaged_training_log_is_one_line(tmp_path):
    out = tmp_path / "run"
    (out / "train").mkdir(parents=True)
    (out / "run.json").write_text(json.dumps({"profile": "tiny", "stages": {}}))
    (out / "train" / "rmpc-paper.jsonl").write_text('{"iteration": 1}\n{\n')
    one_error_line(cli("reproduce", "--report-only", "--out", out), "rmpc-paper.jsonl:2")


# -- a folder the harness makes inside an output is never a planted link ------------------
def test_suite_report_refuses_a_linked_figures_folder_before_writing(tmp_path):
    copy = committed_copy(tmp_path)
    shutil.rmtree(copy / "figures", ignore_errors=True)
    mine = tmp_path / "my-figures"
    mine.mkdir()
    (mine / "errors.png").write_text("my own plot")
    (copy / "figures").symlink_to(mine)
    (copy / "leaderboard.md").unlink(missing_ok=True)
    one_error_line(cli("suite", "report", "--out", copy), "figures", "symbolic link")
    assert (mine / "errors.png").read_text() == "my own plot" and [p.name for p in mine.iterdir()] == [
        "errors.png"
    ]
    assert not (copy / "leaderboard.md").exists()


@pytest.mark.parametrize("link", ["p", "p/verify", "p/verify/mlp"])
def test_a_stage_never_writes_through_a_linked_folder_of_the_run(tmp_path, link):
    out, mine = tmp_path / "out", tmp_path / "mine"
    mine.mkdir()
    (out / link).parent.mkdir(parents=True, exist_ok=True)
    (out / link).symlink_to(mine)
    report = out / "p" / "verify" / "mlp" / "report.json"
    ran: list = []
    with pytest.raises(HarnessError, match="symbolic link"):
        Run(out, {"profile": "t"}).run(
            Stage("verify", ["a"], [report], owned=[report.parent]), echo=lambda s: None, call=ran.append
        )
    assert ran == [] and list(mine.iterdir()) == []


def test_suite_run_refuses_a_linked_stage_folder_before_any_stage(tmp_path):
    out, mine = tmp_path / "suite", tmp_path / "mine"
    mine.mkdir()
    (out / "double_integrator").mkdir(parents=True)
    (out / "double_integrator" / "timing").symlink_to(mine)
    the_plan = plan(PROFILES["tiny"], out, policies=("rmpc-balanced",))
    calls: list = []
    with pytest.raises(HarnessError, match="timing"):
        execute(
            Run(out, {"profile": "tiny"}), the_plan, echo=lambda s: None, local=fake_call({}, calls, the_plan)
        )
    assert calls == [] and list(mine.iterdir()) == []


def test_make_folder_refuses_a_link_below_the_root_and_a_file_in_the_way(tmp_path):
    from harness.io import OutputError, make_folder

    (tmp_path / "real").mkdir()
    (tmp_path / "root").symlink_to(tmp_path / "real")  # the root itself is the user's choice
    assert make_folder(tmp_path / "root", tmp_path / "root" / "a" / "b") == tmp_path / "root" / "a" / "b"
    (tmp_path / "real" / "link").symlink_to(tmp_path)
    (tmp_path / "real" / "file").write_text("x")
    for bad in ("link/c", "file/c"):
        with pytest.raises(OutputError):
            make_folder(tmp_path / "root", tmp_path / "root" / bad)


# -- a rerun removes a recorded output only while it is the file the stage made -----------
def test_a_users_file_appended_to_the_recorded_outputs_is_kept(tmp_path):
    out = tmp_path / "out"
    data = out / "p" / "dataset"
    made = data / "dataset.json"
    Run(out, {"profile": "t"}).run(
        Stage("data", ["a"], [made], owned=[data]), echo=lambda s: None, call=_writes(made)
    )
    mine = data / "thesis.txt"
    mine.write_text("four years of work")
    record = json.loads((out / "run.json").read_text())
    outputs = record["stages"]["data"]["outputs"]
    planted = dict(outputs[0] if isinstance(outputs, list) else next(iter(outputs.values())))
    if isinstance(outputs, list):
        outputs.append("p/dataset/thesis.txt")
    else:  # a copied identity of the stage's own file does not match the user's
        outputs["p/dataset/thesis.txt"] = planted
    (out / "run.json").write_text(json.dumps(record))
    seen: list = []
    Run(out, {"profile": "t"}).run(
        Stage("data", ["b"], [made], owned=[data]), echo=lambda s: None, call=_writes(made, seen=seen)
    )
    assert mine.read_text() == "four years of work" and seen == [[]]


def test_a_changed_output_and_an_old_format_list_are_not_removed(tmp_path):
    out = tmp_path / "out"
    data = out / "p" / "dataset"
    made = data / "dataset.json"
    stage = Stage("data", ["a"], [made], owned=[data])
    Run(out, {"profile": "t"}).run(stage, echo=lambda s: None, call=_writes(made))
    made.write_text("edited by the user since")
    seen: list = []
    stage = Stage("data", ["b"], [made], owned=[data])
    Run(out, {"profile": "t"}).run(
        stage, echo=lambda s: None, call=lambda c: seen.append(made.read_text()) or 0
    )
    assert seen == ["edited by the user since"]
    record = json.loads((out / "run.json").read_text())
    record["stages"]["data"]["outputs"] = ["p/dataset/dataset.json"]  # a plain list: no identities
    (out / "run.json").write_text(json.dumps(record))
    Run(out, {"profile": "t"}).run(
        Stage("data", ["c"], [made], owned=[data]), echo=lambda s: None, call=lambda c: 0
    )
    assert made.read_text() == "edited by the user since"


# -- publish: a manifest of ours, an existing file of its kind, no multiply-linked file -----
def test_publish_never_overwrites_an_empty_object_named_like_its_manifest(tmp_path):
    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    dest.mkdir()
    (dest / "suite-policies.json").write_text("{}")
    one_error_line(
        cli("suite", "publish", "--out", out, "--dest", dest), "suite-policies.json", "not written"
    )
    assert (dest / "suite-policies.json").read_text() == "{}" and len(list(dest.iterdir())) == 1


@pytest.mark.parametrize("name", ["double_integrator-rmpc.pt", "double_integrator-rmpc.jsonl"])
def test_publish_never_overwrites_a_listed_file_that_is_not_a_checkpoint_or_log(tmp_path, name):
    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    publish(out, dest)
    (dest / name).write_text("my own work, not a checkpoint nor a log")
    shipped = out / "double_integrator/train" / name.replace("double_integrator-rmpc", "rmpc-balanced")
    shipped.write_text('{"iteration": 2}\n')  # a new run of it: its bytes are not the user's
    one_error_line(cli("suite", "publish", "--out", out, "--dest", dest), name, "not written")
    assert (dest / name).read_text() == "my own work, not a checkpoint nor a log"


def test_publish_refuses_a_hard_link_to_a_file_outside_the_run(tmp_path):
    import os

    out, dest = suite_run(tmp_path / "suite"), tmp_path / "dest"
    secret = tmp_path / "secret.pt"
    secret.write_text("not for shipping")
    ckpt = out / "double_integrator/train/rmpc-balanced.pt"
    ckpt.unlink()
    os.link(secret, ckpt)
    one_error_line(cli("suite", "publish", "--out", out, "--dest", dest), "rmpc-balanced.pt", "link")
    assert not dest.exists()


# -- a relative --out: every stage's paths are absolute -------------------------------------
def test_a_relative_out_gives_stage_commands_absolute_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    the_plan = plan(PROFILES["quick"], Path("s_del"), policies=("rmpc-balanced", "mlp"))
    the_plan.profile = PROFILES["full"]  # the scaling stages too
    the_plan.stages += chain_scaling(PROFILES["full"], the_plan.layout, the_plan.policies)
    for s in the_plan.stages:
        for arg in s.stage.args:
            for part in arg.replace("=", ":").split(":"):
                if "s_del" in part:
                    assert Path(part).is_absolute() and part.startswith(str(tmp_path)), (s.stage.name, arg)


# -- a verify report or training log of the wrong types deeper inside is a damaged row --------
DEEP_DAMAGE = {
    "e is a string": lambda r: r["checks"]["policy_error"]["horizons"][0].update(e="x"),
    "N is a string": lambda r: r["checks"]["policy_error"]["horizons"][0].update(N="5"),
    "a share is a string": lambda r: r["checks"]["constraints"].update(
        skipped=False,
        closed_loop={"policy": {"share": "x", "share_ucb95": 0.1}},
        open_loop={"policy": {"share": 0}},
    ),
    "a cycle's ratio is a string": lambda r: r["checks"]["closed_loop"]["cycles"][0].update(ratio="x"),
    "a ratio CI is a list of strings": lambda r: r["checks"]["closed_loop"]["cycles"][-1].update(
        ratio_ci=["a"]
    ),
    "a gap is an object": lambda r: r["checks"]["bellman"]["horizons"][0].update(cost_gap_mean={}),
    "the gate threshold is a string": lambda r: r.setdefault("thresholds", {}).update(error_from_horizon="5"),
}


@pytest.mark.parametrize("damage", DEEP_DAMAGE.values(), ids=DEEP_DAMAGE.keys())
def test_suite_report_shows_a_report_of_the_wrong_types_inside_as_damaged(tmp_path, damage):
    row = _vehicle_mlp_row_after(committed_copy(tmp_path), damage)
    assert row["status"].startswith("damaged verify report"), row["status"]


def test_suite_report_shows_a_training_log_of_the_wrong_types_as_damaged(tmp_path):
    copy = committed_copy(tmp_path)
    (copy / "vehicle" / "train" / "mlp.jsonl").write_text('{"iteration": 3, "wall_s": "x"}\n')
    res = cli("suite", "report", "--out", copy)
    assert res.exit_code == 0, res.output
    vehicle = next(
        t
        for t in json.loads((copy / "leaderboard.json").read_text())["problems"]
        if t["problem"] == "vehicle"
    )
    row = next(r for r in vehicle["policies"] if r["method"] == "mlp")
    assert "damaged training log" in row["train_note"], row
