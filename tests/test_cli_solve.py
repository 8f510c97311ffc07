"""`harness solve`: JSON for scripts, a table for people, exit 2 on bad input."""

import json

import pytest
from click.testing import CliRunner

from harness.cli import main

X0 = "0.5,0.02,-0.1,0.05"
REF = ",".join(["0.3"] * 15)


def run(*args):
    return CliRunner().invoke(main, list(args))


def test_json_one_object_per_horizon():
    res = run(
        "solve",
        "--problem",
        "vehicle",
        "--solver",
        "ipopt",
        "--x0",
        X0,
        "--ref",
        REF,
        "--horizon",
        "1-15",
        "--json",
    )
    assert res.exit_code == 0, res.output
    records = json.loads(res.output)
    assert [r["horizon"] for r in records] == list(range(1, 16))
    keys = {
        "horizon",
        "u",
        "x",
        "cost",
        "status",
        "success",
        "iterations",
        "solve_time_s",
        "solver",
        "problem",
    }
    assert all(keys <= set(r) for r in records)
    assert all(len(r["u"]) == r["horizon"] and len(r["x"]) == r["horizon"] + 1 for r in records)
    assert all(r["success"] and r["solver"] == "ipopt" and r["problem"] == "vehicle" for r in records)


def test_table_for_people():
    res = run("solve", "--x0", X0, "--ref", "0.3,0.3,0.3", "--horizons", "2,3")
    assert res.exit_code == 0
    assert "Solve_Succeeded" in res.output and res.output.splitlines()[0].split()[:2] == ["N", "u0"]


def test_batch_mode_solves_good_lines_and_reports_bad(tmp_path):
    lines = [
        json.dumps({"id": "a", "x0": [0, 0, 0, 0], "ref": [1, 1, 1]}),
        "{not json",
        json.dumps({"id": "b", "x0": [0, 0, 0], "ref": [1, 1, 1]}),
        json.dumps({"id": "c", "x0": [0.1, 0, 0, 0], "ref": [1, 1], "horizon": "1-2"}),
        json.dumps({"id": "d", "x0": [0.1, 0, 0, 0], "ref": [1], "horizon": 3}),
    ]
    path = tmp_path / "in.jsonl"
    path.write_text("\n".join(lines) + "\n")
    res = CliRunner().invoke(main, ["solve", "--input", str(path), "--solver", "fatrop"])
    assert res.exit_code == 2
    out = [json.loads(s) for s in res.stdout.splitlines()]
    assert [(r["id"], r["horizon"]) for r in out] == [("a", 3), ("c", 1), ("c", 2)]
    err = res.stderr
    assert f"{path}:2: not valid JSON" in err
    assert f"{path}:3: x0 needs 4 values" in err
    assert f"{path}:5: horizon 3 needs 3 reference values" in err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--x0", "0.5,nan,0,0", "--ref", REF], "x0 must be finite"),
        (["--x0", "0.5,inf,0,0", "--ref", REF], "x0 must be finite"),
        (["--x0", "0.5,0", "--ref", REF], "x0 needs 4 values"),
        (["--x0", X0, "--ref", "1,2", "--horizon", "5"], "horizon 5 needs 5 reference values"),
        (["--x0", X0, "--ref", REF, "--problem", "boat"], "unknown problem 'boat'"),
        (["--x0", X0, "--ref", REF, "--solver", "snopt"], "unknown solver 'snopt'"),
        (["--x0", X0, "--ref", REF, "--solver-option", "foo=1"], "No such IPOPT option: foo"),
        (["--x0", X0, "--ref", REF, "--solver-option", "tol"], "KEY=VALUE"),
        (["--x0", X0, "--ref", REF, "--horizon", "3-1"], "1 <= A <= B"),
        (["--x0", "a,b", "--ref", REF], "comma-separated numbers"),
        (["--input", "/nonexistent.jsonl"], "cannot read /nonexistent.jsonl"),
        ([], "give --x0 and --ref"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, message):
    res = run("solve", *args)
    assert res.exit_code == 2, res.output
    assert message in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_failed_solve_exits_1():
    res = run("solve", "--x0", "1.5,0.1,0.4,0.3", "--ref", REF, "--solver-option", "max_iter=1", "--json")
    assert res.exit_code == 1
    assert json.loads(res.stdout)[0]["success"] is False
