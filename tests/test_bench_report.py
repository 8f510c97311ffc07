"""``harness bench``: a real (tiny) benchmark run to JSON and report, the verdict logic, bad input,
and the fair-timing tables (p99, overhead split, closed loop, the RTI claim, the load warning)
from a small synthetic benchmark JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from harness.checks.closed_loop import MAX_COST_RATIO
from harness.cli import main
from harness.commands.bench import drop_raw_timings
from harness.timing.report import (
    closed_loop,
    markdown,
    overhead_split,
    per_horizon,
    reference_times,
    rti_claim,
    target_verdict,
    write_report,
)
from harness.timing.runs import Timing, load_run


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
    claim = rti_claim(timings)  # RTI at its fastest: the per-N step (60 us), not the closed loop's 300 us
    assert claim["speed_ratio"] == pytest.approx(3.0) and claim["L_excess"] == pytest.approx(0.03)
    assert claim["threshold"] == MAX_COST_RATIO.default and claim["held"]
    md = markdown(meta, timings, "s.json", None)
    assert "## Closed loop at N = c = 15" in md
    assert "| rmpc native | 20.0 | 40.0 | 80.0 | 150.0x | 10.3 | 1.0300 | 0 |" in md
    assert "speed ratio RTI / RMPC 3.00x; L_RMPC/L_RTI - 1 = +3.00% (threshold 5%): **held**" in md
    # L more than the threshold above RTI's: not held, however fast
    worse = rti_claim(load_run(_write(tmp_path / "w.json", synthetic(rmpc_L=10.6)))[1])
    assert worse["faster"] and not worse["within"] and not worse["held"]
    assert worse["L_excess"] == pytest.approx(0.06)
    # slower than RTI: not held, however good its L (a lower L than RTI's is fine)
    slow = rti_claim(load_run(_write(tmp_path / "x.json", synthetic(rmpc_L=9.0, rmpc_step_us=400)))[1])
    assert slow["within"] and not slow["faster"] and not slow["held"]
    assert slow["speed_ratio"] == pytest.approx(0.15)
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
    from harness.experiments.claims import RTI as RTI_CLAIM
    from harness.experiments.reproduce import bench_numbers, claim_rows

    numbers = bench_numbers(_write(tmp_path / "s.json", synthetic()))
    assert numbers["vs_ipopt"] == {"rmpc native": pytest.approx(200.0)}
    assert numbers["fastest_exact"]["solver"] == "acados (warm)"
    assert numbers["fastest_exact"]["ratios"] == {"rmpc native": pytest.approx(40.0)}
    assert numbers["rti"]["held"] and numbers["rti"]["speed_ratio"] == pytest.approx(3.0)
    rows = {r["claim"]: r for r in claim_rows({}, {}, numbers)}
    assert rows[RTI_CLAIM]["verdict"] == "held"


# -- the performance targets table and the scaling sweeps ---------------------------------------
def entry(name, wall=1.0, **info):
    """A benchmark of one round (a sweep, a training run) with ``extra_info`` = ``info``."""
    stats = {"median": wall, "q1": wall, "q3": wall, "min": wall, "max": wall, "rounds": 1}
    return {"name": name, "extra_info": info, "stats": stats}


def scaling(sweep, sizes, seconds):
    return entry(f"test_{sweep}", sum(seconds), kind="scaling", sweep=sweep, sizes=sizes, seconds=seconds,
                 load_average=[0.5, 0.5, 0.5])  # fmt: skip


def every_target_kind(**changes):
    """Every target kind; targets 1, 3a and 4b met, 2 (results differ), 3b and 4a (share) missed."""
    sweeps = [
        scaling("dataset_samples", [4, 8, 16], [0.5, 1.0, 2.0]),  # slope 1
        scaling("verify_states", [1, 2, 4], [2.0, 2.0 * 2**0.5, 4.0]),  # slope 0.5
        scaling("train_batch", [64, 256, 1024], [0.164, 0.356, 1.124]),  # 0.1 s + 1 ms per row: slope 0.69
        scaling("train_width", [32, 64, 128], [0.1, 0.1, 0.1]),  # slope 0
    ]
    policies = [record("policy", "native", c, 2.0 * c, policy="rmpc:test") for c in (1, 3, 15)]  # slope 1
    curve = [[10.0, 5.0], [80.0, 0.9], [400.0, 0.6]]
    benchmarks = {
        "accuracy": [
            entry("tta[recommended]", 400, kind="time_to_accuracy", variant="recommended",
                  command="harness train X",
                  time_to_1pct_s=80.0, time_to_half_pct_s=None, budget_s=400.0, curve=curve,
                  final_max_eN_percent=0.6, it_per_s=9.5, threads=1, batch=256,
                  levers={"torch.compile": "no gain (0.97x)", "batch 512": "1.3x it/s, worse accuracy"}),
            entry("tta[baseline]", 400, kind="time_to_accuracy", variant="baseline",
                  command="harness train Y",
                  time_to_1pct_s=None, time_to_half_pct_s=None, budget_s=400.0, curve=curve[:2],
                  final_max_eN_percent=1.1, it_per_s=5.0, threads=2, batch=256),
        ],
        "dataset": [
            entry("ds[1]", kind="dataset_throughput", workers=1, solver_share=0.93, solve_call_share=0.97,
                  rows_per_s=200.0),
            entry("ds[2]", kind="dataset_throughput", workers=2, solver_share=0.88, speedup_vs_1_worker=1.9,
                  solves_per_s_per_core=190.0, rows_per_s=380.0),
        ],
        "cache": [
            entry("cache", kind="verify_cache", first_s=60.0, second_s=6.0, speedup=10.0, target_speedup=5,
                  initial_states=5, steps=200, cycles=[1, 15], identical=True),
        ],
        "solver_policy": [
            entry("solver", kind="solver_policy_verify", column_selective_s=100.0, all_columns_s=300.0,
                  target_s=120, initial_states=5, baseline_initial_states=1, baseline_steps=50,
                  baseline_column_selective_s=30.0,
                  identical=False),
        ],
    }  # fmt: skip
    benchmarks.update(changes)
    return {
        "datetime": "2026-01-01T00:00:00",
        "machine_info": {"cpu_count": 2, "load_average": [0.2, 0.2, 0.2]},
        "benchmarks": [*sweeps, *policies, *(b for group in benchmarks.values() for b in group)],
    }


def test_loglog_fit_recovers_a_power_law():
    from harness.timing.runs import loglog_fit

    slope, intercept = loglog_fit([1, 2, 4, 8], [3 * n**0.7 for n in (1, 2, 4, 8)])
    assert slope == pytest.approx(0.7) and np.exp(intercept) == pytest.approx(3.0)
    assert loglog_fit([4], [1.0]) is None and loglog_fit([4, 4], [1.0, 2.0]) is None
    with pytest.raises(ValueError, match="same length"):
        loglog_fit([1, 2], [1.0])
    with pytest.raises(ValueError, match="positive"):
        loglog_fit([1, 2], [1.0, 0.0])


def test_target_rows_missed_rows_first_with_their_reasons(tmp_path):
    from harness.timing.targets import target_rows

    _, timings = load_run(_write(tmp_path / "i.json", every_target_kind()))
    rows = target_rows(timings)
    status = {r["number"]: r["status"] for r in rows}
    assert status == {"1": "met", "2": "MISSED", "3a": "met", "3b": "MISSED", "4a": "MISSED", "4b": "met",
                      "5": "met"}  # fmt: skip
    assert [r["status"] for r in rows] == ["MISSED"] * 3 + ["met"] * 4
    by = {r["number"]: r for r in rows}
    assert by["2"]["reason"] == "results not identical to solving every column"
    assert by["2"]["baseline"] == "all columns 300.00 s vs one column 30.00 s (on 1 initial states, 50 steps)"
    assert (
        by["3a"]["measured"] == "80.00 s"
        and by["3a"]["baseline"] == "not reached in 400.00 s (final max e_N 1.10%)"
    )
    assert by["3b"]["reason"] == "not reached in 400.00 s (final max e_N 0.60%)"
    assert (
        by["4a"]["reason"] == "0.880 < 0.9 with 2 worker(s)"
        and "Solver.solve calls 0.970" in by["4a"]["baseline"]
    )
    assert (
        by["4b"]["measured"] == "1.90x; 190.0 solves/s per core"
        and by["4b"]["baseline"] == "1 worker 200.0 rows/s"
    )
    assert by["1"]["measured"] == "6.00 s (10.00x)" and by["1"]["baseline"] == "first verify 60.00 s"
    assert by["5"]["measured"] == (
        "slopes: dataset_samples 1.00, verify_states 0.50, train_batch 0.69, train_width 0.00, "
        "policy native 1.00"
    )
    # the same run with a slower cache and a faster 2-worker build: those verdicts flip
    slow = entry("cache", kind="verify_cache", first_s=60.0, second_s=20.0, speedup=3.0, identical=True)
    _, timings = load_run(_write(tmp_path / "s.json", every_target_kind(cache=[slow])))
    (row,) = [r for r in target_rows(timings) if r["number"] == "1"]
    assert row["status"] == "MISSED" and row["reason"] == "speed-up 3.00x < 5x"


def test_timing_md_has_the_targets_levers_scaling_and_figures(tmp_path):
    md_path, _, _ = write_report(_write(tmp_path / "i.json", every_target_kind()), tmp_path / "out")
    md = md_path.read_text()
    assert "## Performance targets" in md and "Warning" not in md
    assert md.index("**MISSED**: 0.880 < 0.9") < md.index("| 1 | exact-MPC closed-loop cache")
    assert "| 3a | time to max e_N <= 1% (N = 1..15, held-out vehicle points) | 80.00 s |" in md
    assert "- **torch.compile**: no gain (0.97x)" in md
    assert "- time to accuracy, baseline: `harness train Y`; it per s 5; threads 2; batch 256" in md
    assert "| dataset build wall time against samples | 4, 8, 16 | 500.00 ms, 1.00 s, 2.00 s | " in md
    assert "| policy latency (native) against c | 1, 3, 15 | 2.00 us, 6.00 us, 30.00 us | 1.00 |" in md
    assert (
        "| training time per iteration against batch size | 64, 256, 1024 | 164.00 ms, 356.00 ms, 1.12 s "
        "| 0.69 | 100.00 ms + 1.00 ms per batch row | 0.50 |" in md
    )
    for name in ("dataset_samples", "verify_states", "train_batch", "train_width", "policy_cycles"):
        assert (
            f"(scaling-{name}.png)" in md and (tmp_path / "out" / f"scaling-{name}.png").stat().st_size > 1000
        )
    assert "(time-to-accuracy.png)" in md and (tmp_path / "out" / "time-to-accuracy.png").exists()
    assert "## Other benchmarks" not in md  # every target kind has its own section


def test_absent_kinds_are_not_measured_and_a_busy_run_is_flagged(tmp_path):
    run_ = synthetic(load=(1.5, 0.5, 0.5))  # solvers and one policy timing only
    meta, timings = load_run(_write(tmp_path / "b.json", run_))
    md = markdown(meta, timings, "b.json", None)
    assert md.count("not measured in this run (no kind=") == 6
    assert "**Measured on a busy machine" in md
    # one policy timing: the policy sweep has a single c, so target 5 is missed for that reason too
    assert (
        "**MISSED**: not measured: dataset_samples, verify_states, train_batch, train_width; "
        "one size only (no slope): policy_cycles" in md
    )
    assert "Sweeps dataset_samples, verify_states, train_batch, train_width: not measured in this run." in md


def test_a_malformed_target_entry_is_exit_2(tmp_path):
    cache = entry("cache", kind="verify_cache", first_s=1.0, speedup=2.0, identical=True)
    bad = every_target_kind(cache=[cache])
    result = run("--from-json", str(_write(tmp_path / "bad.json", bad)), "--out", str(tmp_path))
    assert result.exit_code == 2 and "cache (kind verify_cache) lacks second_s" in result.output
    bad = every_target_kind()
    bad["benchmarks"][0]["extra_info"]["seconds"] = [1.0]
    result = run("--from-json", str(_write(tmp_path / "bad2.json", bad)), "--out", str(tmp_path))
    assert result.exit_code == 2 and "must be lists of the same length" in result.output
    assert len(result.output.strip().splitlines()) == 1
    bad = every_target_kind()
    next(b for b in bad["benchmarks"] if b["name"] == "tta[recommended]")["extra_info"]["curve"] = [
        [1.0, 2, 3]
    ]
    result = run("--from-json", str(_write(tmp_path / "bad3.json", bad)), "--out", str(tmp_path))
    assert result.exit_code == 2 and "tta[recommended]: curve must be" in result.output
