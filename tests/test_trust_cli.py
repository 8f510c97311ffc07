"""Untrusted input to solve, train, bench and reproduce: one ``Error:`` line and exit 2, never a traceback.

Every test drives the command line (``harness.cli.main``) so that it means the same on any
version of the code: a bad line in a batch, a bad ``--x0``/``--ref``, JSON output of values
that overflow, and output paths that cannot be written are found before any work is done.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from harness.cli import main

X0 = [0.5, 0.02, -0.1, 0.05]
GOOD = json.dumps({"id": "good", "x0": X0, "ref": [0.3, 0.3, 0.3]})


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def one_error_line(res, *needles):
    """Exit 2, a single ``Error: ...`` line on stderr naming every needle, and no traceback."""
    assert res.exit_code == 2, (res.output, res.exception)
    assert isinstance(res.exception, SystemExit), res.exception
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.stderr
    assert all(n in lines[0] for n in needles), lines[0]


def strict_loads(text):
    """``json.loads`` that refuses the non-standard NaN, Infinity and -Infinity."""

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


# -- 1. a bad line of `solve --input` is an error of its own line ---------------------------
BAD_LINES = {
    "empty ref": json.dumps({"x0": X0, "ref": []}),
    "deeply nested line": "[" * 10_000,
    "deeply nested x0": '{"x0": ' + "[" * 10_000 + "]" * 10_000 + ', "ref": [1]}',
    "string in ref": json.dumps({"x0": X0, "ref": [0.3, "a"]}),
    "boolean in x0": json.dumps({"x0": [True, 0, 0, 0], "ref": [0.3]}),
    "null in ref": json.dumps({"x0": X0, "ref": [None]}),
    "int too large for a float": '{"x0": [1' + "0" * 400 + ', 0, 0, 0], "ref": [0.3]}',
    "ragged ref": json.dumps({"x0": X0, "ref": [1, [2]]}),
    "object as ref": json.dumps({"x0": X0, "ref": {"a": 1}}),
}


@pytest.mark.parametrize("bad", BAD_LINES.values(), ids=BAD_LINES.keys())
def test_a_bad_batch_line_is_reported_and_the_later_lines_are_solved(tmp_path, bad):
    path = tmp_path / "in.jsonl"
    path.write_text(f"{GOOD}\n{bad}\n{GOOD}\n")
    res = run("solve", "--input", path)
    assert res.exit_code == 2, (res.output, res.exception)
    assert isinstance(res.exception, SystemExit), res.exception
    assert [strict_loads(s)["id"] for s in res.stdout.splitlines()] == ["good", "good"]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {path}:2: "), res.stderr


def test_every_bad_line_is_reported_in_one_batch(tmp_path):
    path = tmp_path / "in.jsonl"
    path.write_text("\n".join([*BAD_LINES.values(), GOOD]) + "\n")
    res = run("solve", "--input", path)
    assert res.exit_code == 2, (res.output, res.exception)
    assert [strict_loads(s)["id"] for s in res.stdout.splitlines()] == ["good"]
    prefixes = [line.split(": ")[1] for line in res.stderr.strip().splitlines()]
    assert prefixes == [f"{path}:{n}" for n in range(1, len(BAD_LINES) + 1)], res.stderr


@pytest.mark.parametrize("content", [b'\xff\xfe{"x0": [0, 0, 0, 0], "ref": [1]}\n', None])
def test_a_batch_file_that_cannot_be_read_is_one_line(tmp_path, content):
    path = tmp_path / "in.jsonl"
    if content is not None:
        path.write_bytes(content)
    one_error_line(run("solve", "--input", path), f"cannot read {path}")


# -- 2. a bad --x0 / --ref / --horizon is one line, before any solve -------------------------
@pytest.mark.parametrize(
    "args, message",
    [
        (["--ref", ""], "--ref"),
        (["--ref", ","], "--ref"),
        (["--ref", "nan"], "finite"),
        (["--ref", "1,inf,1"], "finite"),
        (["--x0", "1,2", "--ref", "1"], "x0 needs 4 values"),
        (["--x0", "", "--ref", "1"], "x0 needs 4 values"),
        (["--ref", "1", "--horizon", "0"], "horizon"),
        (["--ref", "1,2", "--horizon", "99"], "horizon 99 needs 99"),
        (["--ref", "1,2", "--horizon", "1,99"], "horizon 99 needs 99"),
    ],
)
def test_a_bad_point_on_the_command_line_is_one_line(args, message):
    if "--x0" not in args:
        args = ["--x0", ",".join(map(str, X0)), *args]
    res = run("solve", *args)
    one_error_line(res, message)
    assert res.stdout == ""  # nothing solved, not even the horizons that were fine


def test_check_point_and_the_solver_raise_domain_errors_for_any_bad_input(vehicle):
    from harness.solvers import get_solver

    from harness.errors import HarnessError

    for x0, ref, horizon in [
        (["a", 0, 0, 0], [0.3], 1),
        ([True, 0, 0, 0], [0.3], 1),
        ([10**400, 0, 0, 0], [0.3], 1),
        ([0, 0, 0, 0], [[1, 2], [3]], 1),
        ([0, 0, 0, 0], [[1, 2], [3, 4]], 1),  # the vehicle's references are single numbers
        ([0, 0, 0, 0], [0.3], -1),
        ([0, 0, 0, 0], [0.3], 1.5),
    ]:
        with pytest.raises(HarnessError):
            vehicle.check_point(x0, ref, horizon)
    solver = get_solver("ipopt", vehicle)
    for horizon in (0, -1):
        with pytest.raises(HarnessError, match="horizon"):
            solver.solve(np.zeros(4), np.zeros((0, 1)), horizon)


# -- 3. JSON output is standard JSON: a cost that overflows is null --------------------------
def test_json_output_writes_null_for_an_overflowing_cost(tmp_path, monkeypatch):
    monkeypatch.setattr("harness.problems.base.INPUT_SCALE", float("inf"))  # let absurd refs reach a solver
    x0 = ",".join(map(str, X0))
    res = run("solve", "--x0", x0, "--ref", "1e300,1e300", "--json")
    assert res.exit_code == 1, (res.output, res.exception)
    (record,) = strict_loads(res.stdout)
    assert record["cost"] is None and record["success"] is False

    path = tmp_path / "in.jsonl"
    path.write_text('{"id": NaN, "x0": [0.5, 0.02, -0.1, 0.05], "ref": [1e300]}\n')
    res = run("solve", "--input", path)
    assert res.exit_code == 1, (res.output, res.exception)
    record = strict_loads(res.stdout)
    assert record["id"] is None and record["cost"] is None


# -- 4. train: every output path is checked before anything is trained -----------------------
TRAIN = ["train", "--arch", "small", "--iterations", "2", "--batch", "4", "--checkpoint-every", "1"]


TRAIN_CASES = {
    "out is a directory": (["--out", "adir"], "is a directory"),
    "out's parent is a file": (["--out", "afile/p.pt"], "is not a directory"),
    "log is a directory": (["--out", "p.pt", "--log", "adir"], "is a directory"),
    "log's parent is a file": (["--out", "p.pt", "--log", "afile/l.jsonl"], "is not a directory"),
    "a later run's path is a directory": (["--out", "p.pt", "--runs", "2"], "p-run1.pt is a directory"),
    "log is the checkpoint": (["--out", "p.jsonl"], "checkpoint"),
}


@pytest.mark.parametrize("args, message", TRAIN_CASES.values(), ids=TRAIN_CASES.keys())
def test_train_refuses_an_unwritable_output_before_training(tmp_path, args, message):
    (tmp_path / "adir").mkdir()
    (tmp_path / "p-run1.pt").mkdir()
    (tmp_path / "afile").write_text("x")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    paths = [a if a.startswith("--") or a.isdigit() else tmp_path / a for a in args]
    one_error_line(run(*TRAIN, *paths), message)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # no checkpoint, log or .tmp


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="needs /proc")
def test_train_refuses_a_directory_no_file_can_be_created_in():
    # /proc takes no new files, not even root's: the check tries, as the save would
    one_error_line(run(*TRAIN, "--out", "/proc/harness-test/p.pt"), "cannot write")


# -- 5. bench and reproduce check --out before any work --------------------------------------
def test_bench_refuses_an_out_that_is_a_file(tmp_path):
    (tmp_path / "afile").write_text("x")
    one_error_line(run("bench", "--out", tmp_path / "afile", "-k", "no_such_benchmark"), "not a directory")
    one_error_line(run("bench", "--out", tmp_path / "afile" / "sub", "--quick"), "not a directory")


def test_bench_refuses_a_json_path_that_is_a_directory_before_running(tmp_path):
    (tmp_path / "benchmarks" / "n.json").mkdir(parents=True)
    res = run("bench", "--out", tmp_path, "--name", "n", "--quick", "-k", "ipopt-cold-N1")
    one_error_line(res, "is a directory")
    assert res.stdout == ""  # the suite did not run


def test_reproduce_refuses_an_out_that_is_a_file(tmp_path):
    (tmp_path / "afile").write_text("x")
    res = run("reproduce", "--profile", "tiny", "--out", tmp_path / "afile")
    one_error_line(res, "not a directory")
    assert res.stdout == ""


def test_reproduce_refuses_a_readme_without_the_markers_before_any_stage(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# no markers\n")
    res = run("reproduce", "--profile", "tiny", "--out", tmp_path / "out", "--readme", readme)
    one_error_line(res, "markers")
    assert not (tmp_path / "out" / "dataset").exists()


# -- 6. a run.json that is not a run record is one line --------------------------------------
@pytest.mark.parametrize(
    "content",
    [
        b"[1, 2]",
        b'"a string"',
        b'{"stages": []}',
        b'{"stages": {"dataset": "done"}}',
        b'{"stages": {"dataset": {"command": 1}}}',
        b'{"stages": {"dataset": {"command": "x", "finished": 3}}}',
        b"{not json",
        b"[" * 10_000,
        b"\xff\xfe",
    ],
)
def test_reproduce_refuses_a_corrupt_run_json(tmp_path, content):
    (tmp_path / "run.json").write_bytes(content)
    res = run("reproduce", "--profile", "tiny", "--out", tmp_path)
    one_error_line(res, "run.json")
    assert (tmp_path / "run.json").read_bytes() == content  # left for the user to look at
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]


def test_a_users_file_named_as_an_output_is_never_overwritten(tmp_path):
    """Found by the CLI fuzz test: export --out points.jsonl replaced the user's file. Outputs the
    harness wrote itself (an earlier export, checkpoint or log) are still replaced."""
    mine = tmp_path / "points.jsonl"
    mine.write_text("mine\n")
    pretrained = Path(__file__).resolve().parent.parent / "policies" / "pretrained" / "vehicle-rmpc.pt"
    export = ["export", "--policy", f"rmpc:{pretrained}", "--format", "onnx"]
    one_error_line(run(*export, "--out", mine), "was not written by the harness")
    one_error_line(run(*TRAIN, "--out", mine), "was not written by the harness")
    one_error_line(run(*TRAIN, "--out", tmp_path / "c.pt", "--log", mine), "was not written by the harness")
    assert mine.read_text() == "mine\n"
    for _ in range(2):  # the second run replaces what the first wrote
        assert run(*export, "--out", tmp_path / "p.onnx").exit_code == 0
        assert run(*TRAIN, "--out", tmp_path / "c.pt").exit_code == 0
