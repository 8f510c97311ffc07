"""Claims and figures that can be trusted: a speed claim uses the fastest timing of its baseline and
names it, bands over positive quantities never go negative (the bootstrap, never a Student-t
interval), and the caches live where the platform keeps caches (XDG_CACHE_HOME on Linux)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.experiments.claims import RTI as RTI_CLAIM
from harness.experiments.reproduce import bench_numbers, claim_rows, training_curves
from harness.stats import MAX_BOOTSTRAP, bootstrap_ci
from harness.timing.report import rti_claim, rti_claim_text
from harness.timing.runs import load_run
from tests.test_bench_report import closed, record

US = 1e-6


def latency_rti(median_us: float, problem: str = "vehicle") -> dict:
    """A per-problem latency benchmark's RTI row (``harness/timing/benchmarks/test_problem_latency.py``)."""
    m = median_us * US
    stats = {"median": m, "q1": 0.9 * m, "q3": 1.1 * m, "max": 3 * m, "rounds": 50, "p99": 2 * m}
    extra = {"kind": "problem_latency", "role": "rti", "label": "acados-rti", "backend": "acados-rti",
             "problem": problem, "n_x": 6, "n_u": 1, "N": 15, "start": "warm"}  # fmt: skip
    return {"name": f"test_solver_latency[{problem}-acados-rti]", "stats": stats, "extra_info": extra}


def bench_run(tmp_path, *rti_rows: dict) -> list:
    """A bench JSON with the closed loop (RTI 300 us/step, RMPC 20 us/step) and ``rti_rows``."""
    data = {
        "datetime": "2026-01-01T00:00:00",
        "machine_info": {"cpu_count": 2, "load_average": [0.1, 0.1, 0.1]},
        "benchmarks": [
            closed("acados-rti", 300, 900, 10.0),
            closed("rmpc native", 20, 40, 10.3),
            *rti_rows,
        ],
    }
    path = tmp_path / "run.json"
    path.write_text(json.dumps(data))
    return path


# -- the RTI claim uses the fastest RTI timing of the run and says which ------------------------
def test_the_rti_claim_takes_the_per_problem_latency_step_when_it_is_the_fastest(tmp_path):
    path = bench_run(tmp_path, latency_rti(100), latency_rti(10, problem="cartpole"))
    claim = rti_claim(load_run(path)[1])
    # the vehicle's latency step (100 us), not the closed loop's 300 us nor another problem's 10 us
    assert claim["rti_step_s"] == pytest.approx(100 * US)
    assert claim["speed_ratio"] == pytest.approx(5.0) and claim["held"]
    text = rti_claim_text(claim)
    assert "RTI 100.0 us/step" in text and "per-problem latency benchmark" in text
    assert "the closed-loop step (Solver.solve): 300.0 us" in text  # the slower timing is named beside it
    row = {r["claim"]: r for r in claim_rows({}, {}, bench_numbers(path))}[RTI_CLAIM]
    assert "per-problem latency benchmark" in row["measured"] and "5.00x" in row["measured"]


def test_the_rti_claim_takes_the_closed_loop_step_when_it_is_the_fastest(tmp_path):
    path = bench_run(tmp_path, record("rti", "acados-rti", 15, 400, "warm"))
    claim = rti_claim(load_run(path)[1])
    assert claim["rti_step_s"] == pytest.approx(300 * US) and claim["speed_ratio"] == pytest.approx(15.0)
    text = rti_claim_text(claim)
    assert "RTI 300.0 us/step" in text and "used: the closed-loop step" in text
    assert "`rti-acados-rti-warm-15`: 400.0 us" in text


def test_the_rti_claim_takes_the_per_n_rti_step_and_its_p99(tmp_path):
    path = bench_run(tmp_path, record("rti", "acados-rti", 15, 60, "warm"), record("rti", "acados-rti", 7, 5))
    claim = rti_claim(load_run(path)[1])
    # the step at the claim's N = 15 (60 us), never a shorter horizon's 5 us
    assert claim["rti_step_s"] == pytest.approx(60 * US) and claim["speed_ratio"] == pytest.approx(3.0)
    assert claim["rti_p99_s"] is None  # that benchmark kept no p99: none is made up
    assert "p99 n/a vs 40.0" in rti_claim_text(claim)


# -- bands over positive quantities: the bootstrap, never negative ------------------------------
def test_training_band_over_high_variance_positive_runs_stays_positive_and_is_the_bootstrap():
    errors = [0.001, 0.002, 0.5]  # e_N of three runs at one iteration: a t interval reaches -0.55
    log = [{"run": r, "iteration": 10, "wall_s": 1.0, "e_N": {"5": e}} for r, e in enumerate(errors)]
    band = training_curves(log)["curves"][5]
    ci = bootstrap_ci(np.array(errors))
    assert band["mean"] == [pytest.approx(np.mean(errors))]
    assert band["lo"] == [ci["low"]] and band["hi"] == [ci["high"]]
    assert 0 < band["lo"][0] < band["mean"][0] < band["hi"][0]


def test_a_diverged_run_leaves_no_mean_and_no_band():
    log = [{"run": r, "iteration": 10, "wall_s": 1.0, "e_N": {"5": e}} for r, e in enumerate([0.1, None])]
    band = training_curves(log)["curves"][5]
    assert np.isnan(band["mean"][0]) and np.isnan(band["lo"][0]) and np.isnan(band["hi"][0])


@pytest.mark.parametrize(
    "values",
    [
        np.array([0.0, 0.0, 0.0, 5.0]),  # few samples, not all positive: t reaches -2.7
        np.r_[np.full(MAX_BOOTSTRAP, 1.0), 1e9],  # many, one huge: t reaches -1.9e5
    ],
    ids=["few-with-zeros", "many-heavy-tail"],
)
def test_the_fallbacks_of_the_bootstrap_never_leave_the_samples_range(values):
    ci = bootstrap_ci(values)
    assert values.min() <= ci["low"] <= ci["estimate"] <= ci["high"] <= values.max()
    assert ci["method"] != "student-t"


def test_a_t_interval_inside_the_samples_range_is_kept_for_many_samples():
    values = np.random.default_rng(0).uniform(1.0, 2.0, size=MAX_BOOTSTRAP + 1)
    ci = bootstrap_ci(values)
    assert ci["method"] == "student-t" and 1.0 < ci["low"] < ci["high"] < 2.0


# -- the caches: the platform's user cache directory, overridable ------------------------------
CACHE_VARIABLES = ("RMPC_HARNESS_CACHE", "RMPC_ACADOS_CACHE", "RMPC_NATIVE_CACHE")


def test_every_cache_root_is_under_xdg_cache_home(tmp_path, monkeypatch):
    from harness.policies import native
    from harness.solvers import acados

    from harness import mpc_cache

    for name in CACHE_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    root = tmp_path / "xdg" / "rmpc-harness"
    assert mpc_cache.default_root() == root
    assert acados.cache_root() == root / "acados"
    assert native.cache_dir() == root / "native"


def test_the_cache_variables_still_win_over_xdg_cache_home(tmp_path, monkeypatch):
    from harness.policies import native
    from harness.solvers import acados

    from harness import mpc_cache

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    for name in CACHE_VARIABLES:
        monkeypatch.setenv(name, str(tmp_path / name))
    assert mpc_cache.default_root() == tmp_path / "RMPC_HARNESS_CACHE"
    assert acados.cache_root() == tmp_path / "RMPC_ACADOS_CACHE"
    assert native.cache_dir() == tmp_path / "RMPC_NATIVE_CACHE"


@pytest.mark.parametrize("command", [["verify"], ["dataset", "cache", "list"], ["dataset", "cache", "clear"]])
def test_the_cache_help_names_the_platform_cache_directory(command):
    text = " ".join(CliRunner().invoke(main, [*command, "--help"], terminal_width=100).output.split())
    assert "$RMPC_HARNESS_CACHE, else the platform's user cache dir" in text
    assert "($XDG_CACHE_HOME/rmpc-harness on Linux)" in text
    assert "~/.cache" not in text
