"""``harness bench``: a real (tiny) benchmark run to JSON and report, the verdict logic, bad input,
and the fair-timing tables (p99, overhead split, closed loop, the RTI claim, the load warning)
from a small synthetic benchmark JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from harness.bench_report import (
    Timing,
    closed_loop,
    load_run,
    markdown,
    overhead_split,
    per_horizon,
    reference_times,
    rti_claim,
    target_verdict,
    write_report,
)
from harness.checks.closed_loop import MAX_COST_RATIO
from harness.cli import main
from harness.commands.bench import drop_raw_timings


def run(*args):
    return CliRunner().invoke(main, ["-q", "bench", *args])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    select = "test_exact_solve and ipopt and cold and N1]"
    result = run("--quick", "--report", "--name", "tiny", "--out", str(out), "-k", select)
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
        "certified_rate": 1.0,
    }
    # raw per-call timings are dropped (tens of MB for fast calls); the statistics stay, p99 added
    assert "data" not in bench["stats"] and bench["stats"]["rounds"] >= 1
    assert bench["stats"]["min"] <= bench["stats"]["p99"] <= bench["stats"]["max"]
    assert len(data["machine_info"]["load_average_before"]) == 3
    md = (out / "timing.md").read_text()
    median_us = f"{bench['stats']['median'] * 1e6:,.1f}"
    p99_us = f"{bench['stats']['p99'] * 1e6:,.1f}"
    assert f"| ipopt (cold) | solver | {median_us} | {p99_us}" in md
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
    assert "| rmpc native | policy | 40.0 |  |  | 8.0 | 100 |  | 25.0x | 7.5x |" in md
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


# -- the fair-timing tables, from a synthetic benchmark JSON ----------------------------------
US = 1e-6


def record(kind, backend, n, median_us, start="", data=None, **info):
    """One pytest-benchmark entry; ``data`` (seconds) are the raw timings, as pytest writes them."""
    m = median_us * US
    stats = {"median": m, "q1": 0.9 * m, "q3": 1.1 * m, "min": 0.8 * m, "max": 3 * m, "rounds": 100}
    stats["iterations"] = 1
    if data is not None:
        stats.update(data=list(data), min=min(data), max=max(data), rounds=len(data))
    extra = {"kind": kind, "backend": backend, "N": n, **({"start": start} if start else {}), **info}
    return {"name": f"{kind}-{backend}-{start}-{n}", "extra_info": extra, "stats": stats}


def closed(backend, median_us, p99_us, L, failed=0):
    entry = record("closed_loop", backend, 15, 1e5)
    entry["extra_info"].update(
        step_median_s=median_us * US, step_p99_s=p99_us * US, step_max_s=2 * p99_us * US,
        L_mean=L, L=[L], steps=200, states=1, failed_steps=failed, reference="sine:amplitude=1,period=5",
    )  # fmt: skip
    return entry


#: 1901..2100 us, one each: the 99th percentile (linear interpolation) is 2098.01 us
RAW = [(1900 + i) * US for i in range(1, 201)]


def synthetic(load=(0.2, 0.2, 0.2), rmpc_L=10.3, rmpc_step_us=20.0):
    return {
        "datetime": "2026-01-01T00:00:00",
        "machine_info": {"cpu_count": 2, "load_average": list(load), "cpu_model": "test cpu"},
        "benchmarks": [
            record("solver", "ipopt", 15, 2000, "warm", data=RAW, certified_rate=1.0),
            record("wrapper", "ipopt", 15, 2300, "warm", certified_rate=1.0),
            record("wall", "ipopt", 15, 2400, "warm", certified_rate=1.0),
            record("solver", "acados", 15, 400, "warm", certified_rate=0.8),
            record("wrapper", "acados", 15, 430, "warm", certified_rate=0.8),
            record("wall", "acados", 15, 450, "warm", certified_rate=0.8),
            record("rti", "acados-rti", 15, 60, "warm", qp_success_rate=0.6, max_du_from_optimum=0.02),
            record("wrapper", "acados-rti", 15, 100, "warm", certified_rate=0.0, qp_success_rate=0.6),
            record("policy", "native", 15, 10, policy="rmpc:test"),
            closed("ipopt", 3000, 9000, 10.0),
            closed("acados-rti", 300, 900, 10.0),
            closed("rmpc native", rmpc_step_us, 40, rmpc_L),
        ],
    }


def test_p99_is_kept_from_the_raw_timings(tmp_path):
    path = _write(tmp_path / "raw.json", synthetic())
    expected = float(np.percentile(RAW, 99))
    # straight from pytest (raw timings kept): computed when read
    _, timings = load_run(path)
    core = next(t for t in timings if t.kind == "solver" and t.backend == "ipopt")
    assert core.p99 == pytest.approx(2098.01 * US) and core.worst == pytest.approx(2100 * US)
    # harness bench drops the raw timings but keeps their 99th percentile in the stats
    drop_raw_timings(path, [1.0, 2.0, 3.0])
    data = json.loads(path.read_text())
    stats = data["benchmarks"][0]["stats"]
    assert "data" not in stats and stats["p99"] == pytest.approx(expected)
    assert data["machine_info"]["load_average_before"] == [1.0, 2.0, 3.0]
    meta, timings = load_run(path)
    md = markdown(meta, timings, "raw.json", None)
    assert "| ipopt (warm) | solver | 2,000.0 | 2,098.0 | 2,100.0 |" in md


def test_overhead_split_and_rti_never_the_fastest_exact(tmp_path):
    meta, timings = load_run(_write(tmp_path / "s.json", synthetic()))
    rows = {(r["backend"], r["start"]): r for r in overhead_split(timings)}
    ipopt = rows["ipopt", "warm"]
    assert ipopt["overhead_s"] == pytest.approx(300 * US) and ipopt["certificate_s"] == pytest.approx(
        100 * US
    )
    assert ipopt["wall_s"] == pytest.approx(2400 * US)
    assert not rows["acados-rti", "warm"]["exact"] and rows["acados-rti", "warm"]["certificate_s"] is None
    md = markdown(meta, timings, "s.json", None)
    assert "## Overhead split at N = 15" in md
    assert "| ipopt | warm | 2,000.0 | 300.0 | 100.0 | 2,400.0 |" in md
    assert "| acados | warm | 400.0 | 30.0 | 20.0 | 450.0 |" in md and "| 89% | 80% |" in md
    # the RTI step (60 us) and the Python-call rows are in the N = 15 table, never its reference
    at_15 = per_horizon(timings)[15]
    assert {t.kind for t in at_15} == {"solver", "rti", "wrapper", "wall", "policy"}
    assert reference_times(at_15)["fastest exact"] == pytest.approx(400 * US)
    assert "| acados-rti (warm) | rti | 60.0 |" in md and "QP 60%, max abs(u - u*) 2.0e-02" in md
    assert "| acados (warm) Python call | wrapper | 430.0 |" in md
    assert "| acados (warm) | solver | 400.0 |  | 1,200.0 | 80.0 | 100 | 80% | 5.0x | 1.0x |" in md
    assert "the fastest exact solver at N = 15, acados (warm): 400.0 us -> 40.0x" in md


def test_closed_loop_table_and_the_rti_claim(tmp_path):
    meta, timings = load_run(_write(tmp_path / "s.json", synthetic()))
    rows = {r["controller"]: r for r in closed_loop(timings)}
    assert rows["rmpc native"]["L_ratio"] == pytest.approx(1.03) and rows["ipopt"]["L_ratio"] == 1.0
    claim = rti_claim(timings)
    assert claim["speed_ratio"] == pytest.approx(15.0) and claim["L_excess"] == pytest.approx(0.03)
    assert claim["threshold"] == MAX_COST_RATIO.default and claim["held"]
    md = markdown(meta, timings, "s.json", None)
    assert "## Closed loop at N = c = 15" in md
    assert "| rmpc native | 20.0 | 40.0 | 80.0 | 150.0x | 10.3 | 1.0300 | 0 |" in md
    assert "speed ratio RTI / RMPC 15.00x; L_RMPC/L_RTI - 1 = +3.00% (threshold 5%): **held**" in md
    # L more than the threshold above RTI's: not held, however fast
    worse = rti_claim(load_run(_write(tmp_path / "w.json", synthetic(rmpc_L=10.6)))[1])
    assert worse["faster"] and not worse["within"] and not worse["held"]
    assert worse["L_excess"] == pytest.approx(0.06)
    # slower than RTI: not held, however good its L (a lower L than RTI's is fine)
    slow = rti_claim(load_run(_write(tmp_path / "x.json", synthetic(rmpc_L=9.0, rmpc_step_us=400)))[1])
    assert slow["within"] and not slow["faster"] and not slow["held"]
    assert slow["speed_ratio"] == pytest.approx(0.75)
    # without the closed-loop benchmark there is no claim
    assert rti_claim([t for t in timings if t.kind != "closed_loop"]) is None


def test_a_busy_machine_is_warned_about_at_the_top(tmp_path):
    meta, timings = load_run(_write(tmp_path / "busy.json", synthetic(load=(1.5, 0.5, 0.5))))
    lines = markdown(meta, timings, "busy.json", None).splitlines()
    assert lines[2].startswith("**Warning: the load average at the start of the run (1.50) exceeded half")
    assert lines[2].endswith("**") and "2 cores" in lines[2]
    meta, timings = load_run(_write(tmp_path / "quiet.json", synthetic(load=(1.0, 3.0, 3.0))))
    assert "Warning" not in markdown(meta, timings, "quiet.json", None)  # 1.0 is half of 2, not over
    # the load before pytest started counts too
    meta["load_average_before"] = [1.2, 0.0, 0.0]
    assert "(1.20) exceeded half" in markdown(meta, timings, "quiet.json", None)
    md, png, _ = write_report(tmp_path / "busy.json", tmp_path / "out")
    assert md.read_text().splitlines()[2].startswith("**Warning") and png.stat().st_size > 1000


def test_reproduce_reads_the_same_numbers_from_the_bench_json(tmp_path):
    from harness.reproduce import RTI_CLAIM, bench_numbers, claims

    numbers = bench_numbers(_write(tmp_path / "s.json", synthetic()))
    assert numbers["vs_ipopt"] == {"rmpc native": pytest.approx(200.0)}
    assert numbers["fastest_exact"]["solver"] == "acados (warm)"
    assert numbers["fastest_exact"]["ratios"] == {"rmpc native": pytest.approx(40.0)}
    assert numbers["rti"]["held"] and numbers["rti"]["speed_ratio"] == pytest.approx(15.0)
    rows = {r["claim"]: r for r in claims({}, {}, numbers["vs_ipopt"], numbers)}
    assert rows[RTI_CLAIM]["verdict"] == "held"
