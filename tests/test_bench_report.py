"""``harness bench``: a real (tiny) benchmark run to JSON and report, the verdict logic, bad input."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from harness.bench_report import Timing, load_run, markdown, target_verdict
from harness.cli import main


def run(*args):
    return CliRunner().invoke(main, ["-q", "bench", *args])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    result = run("--quick", "--report", "--name", "tiny", "--out", str(out), "-k", "ipopt and cold and N1]")
    return out, result


def test_run_writes_json_report_and_figure(tiny_run):
    out, result = tiny_run
    assert result.exit_code == 0, result.output
    data = json.loads((out / "benchmarks" / "tiny.json").read_text())
    assert data["machine_info"]["load_average"] and data["machine_info"]["versions"]["casadi"]
    (bench,) = data["benchmarks"]
    assert bench["extra_info"] == {
        "kind": "solver",
        "backend": "ipopt",
        "start": "cold",
        "N": 1,
        "points": 5,
        "not_success_flagged": 0,
    }
    # raw per-call timings are dropped (tens of MB for fast calls); the statistics stay
    assert "data" not in bench["stats"] and bench["stats"]["rounds"] >= 1
    md = (out / "timing.md").read_text()
    median_us = f"{bench['stats']['median'] * 1e6:,.1f}"
    assert f"| ipopt (cold) | solver | {median_us} |" in md
    assert "## N = 1" in md and (out / "timing.png").stat().st_size > 1000


def test_report_from_json_alone(tiny_run, tmp_path):
    out, _ = tiny_run
    result = run("--from-json", str(out / "benchmarks" / "tiny.json"), "--out", str(tmp_path))
    assert result.exit_code == 0, result.output
    assert (tmp_path / "timing.md").exists()


def timing(kind, backend, n, median, start=""):
    return Timing(kind, backend, start, n, 1, median, median * 0.9, median * 1.1, 100, f"{backend}-{n}")


def test_verdict_compares_with_the_faster_start_and_can_fail():
    rows = [
        timing("solver", "ipopt", 15, 2e-3, "cold"),
        timing("solver", "ipopt", 15, 1e-3, "warm"),
        timing("solver", "fatrop", 15, 0.3e-3, "warm"),
        timing("policy", "native", 15, 40e-6),
    ]
    verdict = target_verdict(rows)
    assert verdict["ipopt"]["ratio"] == pytest.approx(25.0) and not verdict["ipopt"]["met"]
    assert verdict["fatrop"]["ratio"] == pytest.approx(7.5) and not verdict["fatrop"]["met"]
    md = markdown({}, rows, "x.json", None)
    assert md.count("**NOT met**") == 2
    assert "| rmpc native | policy | 40.0 | 8.0 | 100 | 25.0x | 7.5x |" in md
    rows[-1] = timing("policy", "native", 15, 20e-6)
    assert target_verdict(rows)["ipopt"]["met"] and target_verdict(rows)["fatrop"]["met"]


def test_bad_json_is_exit_2(tmp_path):
    missing = run("--from-json", str(tmp_path / "nope.json"), "--out", str(tmp_path))
    assert missing.exit_code == 2 and "cannot read" in missing.output
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    result = run("--from-json", str(broken), "--out", str(tmp_path))
    assert result.exit_code == 2 and "not valid JSON" in result.output
    empty = tmp_path / "empty.json"
    empty.write_text(json.dumps({"benchmarks": [{"name": "x", "stats": None}]}))
    result = run("--from-json", str(empty), "--out", str(tmp_path))
    assert result.exit_code == 2 and "no timings" in result.output
    with pytest.raises(ValueError, match="pytest-benchmark"):
        load_run(_write(tmp_path / "list.json", []))


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return path


def test_selection_matching_nothing_is_exit_2(tmp_path):
    result = run("--quick", "--out", str(tmp_path), "-k", "no_such_benchmark")
    assert result.exit_code == 2 and "no benchmark matches" in result.output


def test_bad_name_is_exit_2(tmp_path):
    result = run("--name", "a/b", "--out", str(tmp_path))
    assert result.exit_code == 2 and "plain file name" in result.output
    assert not (tmp_path / "benchmarks").exists()
