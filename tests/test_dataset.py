"""Datasets: contents against the lq oracle, plain readers, resume after crashes, refusals, failures."""

import dataclasses
import json
import math
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

import harness.dataset as ds
import harness.dataset.build as ds_build
import harness.dataset.store as ds_store
from harness import load_dataset
from harness.checks.data_bellman import check_dataset_bellman
from harness.cli import main
from harness.dataset import DatasetError, build_dataset, check_dataset, describe

SOLVE_PART = ds.solve_part
SMALL = {
    "problem": "lq",
    "samples": 10,
    "horizons": range(1, 6),
    "part_size": 3,
    "workers": 1,
    "progress": False,
}


def rows(path):
    """Every row but its timing, in a fixed order: what two builds must agree on."""
    tables = [pq.read_table(f) for f in sorted((path / "parts").glob("part-*.parquet"))]
    table = pa.concat_tables(tables).drop_columns(["solve_time_s"])
    return sorted(table.to_pylist(), key=lambda r: (r["sample_id"], r["solver"], r["horizon"]))


@pytest.fixture(scope="module")
def lq_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("lq") / "data"
    build_dataset(path, **SMALL)
    return path


def test_rows_are_the_exact_optimum(lq_data, lq):
    data = load_dataset(lq_data)
    assert data.solver == "ipopt" and data.horizons == [1, 2, 3, 4, 5]
    np.testing.assert_array_equal(data.sample_id, np.arange(10))
    assert data.x0.shape == (10, 4) and data.ref.shape == (10, 5, 1)
    for n in data.horizons:
        assert data.u[n].shape == (10, n, 1) and data.x[n].shape == (10, n + 1, 4)
        np.testing.assert_allclose(data.u[n], lq.optimal_controls(data.x0, data.ref, n), atol=1e-8)
        np.testing.assert_allclose(data.x[n], lq.rollout(data.x0, data.u[n]), atol=1e-12)
        np.testing.assert_allclose(data.cost[n], lq.cost(data.x0, data.u[n], data.ref[:, :n]), rtol=1e-12)
        np.testing.assert_array_equal(data.u0()[n], data.u[n][:, 0])
        assert data.success[n].all()
    assert len(data.content_hash) == 64


def test_samples_are_the_samplers(lq_data, lq):
    from harness.sampling import make_sampler

    x0, ref = make_sampler(lq, None, n_ref=5).sample(0, range(10))
    data = load_dataset(lq_data)
    np.testing.assert_array_equal(data.x0, x0)
    np.testing.assert_array_equal(data.ref, ref)


def test_manifest_and_summary(lq_data):
    manifest = json.loads((lq_data / "dataset.json").read_text())
    assert manifest["complete"] and manifest["rows"] == 50 and manifest["n_parts"] == 4
    assert manifest["spec"]["problem"]["name"] == "lq" and manifest["spec"]["seed"] == 0
    assert manifest["spec"]["solvers"][0]["resolved"]["ipopt.tol"] == 1e-10
    assert {"numpy", "casadi", "pyarrow"} <= set(manifest["versions"])
    assert all(len(p["sha256"]) == 64 for p in manifest["parts"].values())
    summary = describe(lq_data)
    assert summary["rows"] == 50 and summary["failures"] == {"ipopt": {}}
    assert sorted(summary["median_solve_time_s"]["ipopt"]) == [1, 2, 3, 4, 5]
    res = CliRunner().invoke(main, ["dataset", "info", str(lq_data)])
    assert res.exit_code == 0 and "rows      50" in res.output and "failures  ipopt: none" in res.output


def test_readable_without_our_code(lq_data):
    import dask.dataframe as dd
    import duckdb
    import pandas as pd
    import polars as pl

    pattern = str(lq_data / "parts" / "*.parquet")
    frame = pd.read_parquet(lq_data / "parts")
    assert len(frame) == 50 and list(frame.columns)[:3] == ["sample_id", "horizon", "solver"]
    assert len(frame.iloc[0]["u"]) == frame.iloc[0]["horizon"]
    assert pl.read_parquet(pattern).height == 50
    assert duckdb.sql(f"select count(*), max(horizon) from '{pattern}'").fetchall() == [(50, 5)]
    assert len(dd.read_parquet(lq_data / "parts").compute()) == 50


def test_same_command_on_a_finished_dataset_does_nothing(lq_data, monkeypatch):
    before = rows(lq_data)
    monkeypatch.setattr(ds_build, "solve_part", lambda task: pytest.fail("a finished part was solved again"))
    build_dataset(lq_data, **SMALL)
    assert rows(lq_data) == before


def test_different_spec_is_refused(lq_data):
    with pytest.raises(DatasetError, match=r"different spec \(seed: 0 \(on disk\) vs 1\)"):
        build_dataset(lq_data, **{**SMALL, "seed": 1})
    res = CliRunner().invoke(
        main,
        [
            "build-dataset",
            "--problem",
            "lq",
            "--samples",
            "11",
            "--horizons",
            "1-5",
            "--part-size",
            "3",
            "--workers",
            "1",
            "--out",
            str(lq_data),
        ],
    )
    assert res.exit_code == 2 and "samples: 10 (on disk) vs 11" in res.output
    assert check_dataset(lq_data) == []  # refused before touching anything


class Crash(Exception):
    pass


def crash_on_call(monkeypatch, owner, attr, at):
    """Make ``owner.attr`` raise on its ``at``-th call, as a kill at that moment would stop the build."""
    original, calls = getattr(owner, attr), []

    def wrapper(*args, **kwargs):
        calls.append(1)
        if len(calls) == at:
            raise Crash(attr)
        return original(*args, **kwargs)

    monkeypatch.setattr(owner, attr, wrapper)


@pytest.mark.parametrize(
    "owner, attr, at, solved_again",
    [
        (os, "replace", 3, 4),  # part 0 written to its temporary name, not renamed
        (ds_store, "write_manifest", 4, 2),  # part 1 renamed into place, manifest not updated: adopted
        (pq, "write_table", 2, 3),  # while encoding part 1
    ],
)
def test_resume_after_a_crash_at_any_step(tmp_path, lq_data, monkeypatch, owner, attr, at, solved_again):
    crash_on_call(monkeypatch, owner, attr, at)
    path = tmp_path / "data"
    with pytest.raises(Crash):
        build_dataset(path, **SMALL)
    monkeypatch.undo()
    assert json.loads((path / "dataset.json").read_text())["complete"] is False
    solved = []
    monkeypatch.setattr(ds_build, "solve_part", lambda task: solved.append(1) or SOLVE_PART(task))
    build_dataset(path, **SMALL)
    assert len(solved) == solved_again
    assert rows(path) == rows(lq_data)
    assert check_dataset(path) == [] and not list(path.glob("parts/.*tmp"))


def test_corrupt_part_is_detected_and_refused(tmp_path):
    path = tmp_path / "data"
    build_dataset(path, **SMALL)
    part = path / "parts" / "part-00001.parquet"
    blob = bytearray(part.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    part.write_bytes(bytes(blob))
    res = CliRunner().invoke(main, ["dataset", "check", str(path)])
    assert res.exit_code == 1 and "FAIL parts/part-00001.parquet: sha256" in res.output
    with pytest.raises(DatasetError, match="parts/part-00001.parquet: sha256"):
        load_dataset(path)
    (path / "parts" / "part-00002.parquet").unlink()
    assert [p.split(":")[0] for p in check_dataset(path)] == [
        "parts/part-00001.parquet",
        "parts/part-00002.parquet",
    ]
    build_dataset(path, **SMALL)  # resuming solves both again
    assert check_dataset(path) == []
    assert CliRunner().invoke(main, ["dataset", "check", str(path)]).exit_code == 0


def test_incomplete_dataset_is_refused_by_load(tmp_path, monkeypatch):
    crash_on_call(monkeypatch, ds_store, "write_manifest", 4)
    with pytest.raises(Crash):
        build_dataset(tmp_path / "d", **SMALL)
    with pytest.raises(DatasetError, match="incomplete: 1 of 4 parts"):
        load_dataset(tmp_path / "d")


def test_failed_solves_are_kept_counted_retried_and_nan(tmp_path):
    path = tmp_path / "fail"
    res = CliRunner().invoke(
        main,
        [
            "-q",
            "build-dataset",
            "--problem",
            "vehicle",
            "--samples",
            "3",
            "--horizons",
            "2-3",
            "--solver-option",
            "max_iter=1",
            "--workers",
            "1",
            "--out",
            str(path),
        ],
    )
    assert res.exit_code == 1, res.output
    failures = "failures  ipopt: solver_failed (Maximum_Iterations_Exceeded) 6"
    assert failures in res.output and "retried   6" in res.output
    table = pq.read_table(path / "parts" / "part-00000.parquet").to_pylist()
    assert all(
        r["retried"] and not r["success"] and r["status"] == "Maximum_Iterations_Exceeded" for r in table
    )
    assert all(r["verdict"] == "solver_failed" and r["stationarity"] > 1e-6 for r in table)
    data = load_dataset(path)
    assert not data.success[2].any() and np.isnan(data.u[3]).all() and np.isnan(data.cost[2]).all()
    result = check_dataset_bellman(data, None, 1e-6, workers=1, progress=False)
    assert not result["passed"] and {f["status"] for f in result["flagged_rows"]} == {"failed in dataset"}
    assert [h["flagged"] for h in result["horizons"]] == [3, 3]


def test_retry_recovers_from_another_guess(vehicle):
    from harness.solvers import CasadiSolver, Starts
    from harness.solvers.certificate import CertifiedSolver
    from harness.solvers.starts import MultistartSolver

    class FailsCold:
        """Its cold starts end off the optimum: the retry from another guess must be kept."""

        name = "fails-cold"

        def __init__(self):
            self.inner = CasadiSolver(vehicle, "ipopt")

        def solve(self, x0, ref, n, warm=None):
            sol = self.inner.solve(x0, ref, n, warm)
            if warm is None:
                u = np.clip(sol.u + 0.01, vehicle.u_min, vehicle.u_max)
                sol = dataclasses.replace(sol, u=u, success=False, status="made_to_fail")
            return sol

    solver = MultistartSolver(CertifiedSolver(FailsCold(), vehicle), vehicle, Starts(exhaustive=False))
    (sol,) = ds.solve_point(solver, vehicle, np.zeros(4), np.ones((3, 1)), [3]).values()
    assert sol.search.tried == 2 and sol.search.start != "cold" and math.isnan(sol.search.gap)
    assert sol.certified and sol.status == "Solve_Succeeded"


def test_a_false_failure_is_kept_as_optimal_without_a_retry(vehicle):
    from harness.solvers import CasadiSolver, Starts
    from harness.solvers.certificate import CertifiedSolver
    from harness.solvers.starts import MultistartSolver

    class SaysFailed:
        name = "says-failed"

        def __init__(self):
            self.inner = CasadiSolver(vehicle, "ipopt")

        def solve(self, x0, ref, n, warm=None):
            return dataclasses.replace(
                self.inner.solve(x0, ref, n, warm), success=False, status="made_to_fail"
            )

    solver = MultistartSolver(CertifiedSolver(SaysFailed(), vehicle), vehicle, Starts(exhaustive=False))
    (sol,) = ds.solve_point(solver, vehicle, np.zeros(4), np.ones((3, 1)), [3]).values()
    assert sol.search.tried == 1 and not sol.success and sol.verdict == "optimal"


def test_points_file(tmp_path, lq):
    lines = [{"x0": [0.1, 0, 0, 0], "ref": [0.5] * 4, "id": "a"}, {"x0": [0, 0.05, 0, 0], "ref": [0.0] * 6}]
    points = tmp_path / "points.jsonl"
    points.write_text("\n".join(json.dumps(line) for line in lines) + "\n\n")
    build_dataset(tmp_path / "p", problem="lq", points=points, horizons=[2, 4], workers=1, progress=False)
    table = pq.read_table(tmp_path / "p" / "parts" / "part-00000.parquet").to_pylist()
    assert [(r["sample_id"], r["point_id"], r["horizon"]) for r in table] == [
        (0, "a", 2),
        (0, "a", 4),
        (1, None, 2),
        (1, None, 4),
    ]
    data = load_dataset(tmp_path / "p")
    np.testing.assert_allclose(data.u[4], lq.optimal_controls(data.x0, data.ref, 4), atol=1e-8)


@pytest.mark.parametrize(
    "content, message",
    [
        (
            '{"x0": [0, 0, 0, 0], "ref": [1, 1, 1]}\n{"x0": [0, 0], "ref": [1, 1, 1]}\n',
            "points.jsonl:2: x0 needs 4 values",
        ),
        ('{"x0": [0, 0, 0, 0], "ref": [1]}\n', "points.jsonl:1: horizon 3 needs 3 reference values"),
        (
            "{oops\n[1]\n",
            "points.jsonl:1: not valid JSON (Expecting property name enclosed in double "
            "quotes) (and 1 more bad lines)",
        ),
        (None, "cannot read"),
    ],
)
def test_unreadable_points_exit_2(tmp_path, content, message):
    points = tmp_path / "points.jsonl"
    if content is not None:
        points.write_text(content)
    res = CliRunner().invoke(
        main,
        [
            "build-dataset",
            "--problem",
            "lq",
            "--points",
            str(points),
            "--horizons",
            "1-3",
            "--workers",
            "1",
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert res.exit_code == 2 and message in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--problem", "plane"], "unknown problem 'plane'"),
        (["--solver", "gurobi"], "unknown solver 'gurobi'"),
        (["--horizons", "5-2"], "horizon range must satisfy"),
        (["--sampler", "missing.toml"], "cannot read sampler spec missing.toml"),
        (["--solver-option", "nonsense"], "--solver-option must look like KEY=VALUE"),
        (["--points", "p.jsonl"], "give either samples or points"),
        (["--solver", "ipopt", "--solver", "ipopt"], "give each solver once"),
        (["--samples", "0"], "0 is not in the range x>=1"),
        (["--scheduler", "nonsense://x"], "cannot use the Dask scheduler 'nonsense://x'"),
    ],
)
def test_bad_specs_exit_2(tmp_path, args, message):
    base = ["build-dataset", "--problem", "lq", "--samples", "2", "--horizons", "1-2", "--workers", "1"]
    res = CliRunner().invoke(main, [*base, *args, "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and message in res.output, res.output


def test_not_a_dataset_exit_2(tmp_path):
    for args in (["dataset", "check", str(tmp_path)], ["dataset", "info", str(tmp_path)]):
        res = CliRunner().invoke(main, args)
        assert res.exit_code == 2 and "is not a dataset (no dataset.json)" in res.output
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="is not empty and holds no dataset.json"):
        build_dataset(tmp_path, **SMALL)
    res = CliRunner().invoke(main, ["verify", "--dataset", str(tmp_path), "--bellman", "--workers", "1"])
    assert res.exit_code == 2 and "is not a dataset" in res.output


def test_bellman_check_of_lq_data_passes_at_1e9(lq_data):
    res = CliRunner().invoke(main, ["-q", "verify", "--dataset", str(lq_data), "--bellman", "--tol", "1e-9"])
    assert res.exit_code == 0, res.output
    out = res.output
    assert out.strip().endswith("PASS") and "  5       40" in out  # N=5: 10 samples x 4 tails


def test_bellman_check_flags_a_non_optimal_row(lq_data):
    data = load_dataset(lq_data)
    data.u[4][7, 2, 0] += 1e-6  # u^4_2 of sample 7 no longer the optimum's
    result = check_dataset_bellman(data, None, 1e-9, workers=1, progress=False)
    assert not result["passed"]
    flagged = [(f["sample_id"], f["horizon"], f["i"]) for f in result["flagged_rows"]]
    assert (7, 4, 2) in flagged and {f[:2] for f in flagged} == {(7, 4)}
    n4 = next(h for h in result["horizons"] if h["N"] == 4)
    assert n4["max_u_dev"] >= 1e-6 - 1e-12 and n4["flagged"] >= 1
    assert check_dataset_bellman(data, 5, 1e-9, workers=1, progress=False)["passed"]  # sample 7 not checked


def test_rows_do_not_depend_on_the_part_size(tmp_path, lq_data):
    build_dataset(tmp_path / "one-part", **{**SMALL, "part_size": 100})
    assert rows(tmp_path / "one-part") == rows(lq_data)


def test_several_solvers_one_row_each(tmp_path, lq):
    path = tmp_path / "two"
    summary = build_dataset(path, **{**SMALL, "samples": 3, "solvers": ["ipopt", "bonmin"]})
    assert summary["rows"] == 3 * 5 * 2 and summary["solvers"] == ["ipopt", "bonmin"]
    for name in ("ipopt", "bonmin"):
        data = load_dataset(path, name)
        assert data.solver == name
        np.testing.assert_allclose(data.u[5], lq.optimal_controls(data.x0, data.ref, 5), atol=1e-6)
    with pytest.raises(DatasetError, match="no rows of solver 'fatrop'; it holds ipopt, bonmin"):
        load_dataset(path, "fatrop")
    res = CliRunner().invoke(main, ["-q", "verify", "--dataset", str(path), "--bellman", "--samples", "2"])
    assert res.exit_code == 0, res.output
    out = res.output
    assert "(ipopt, 2 samples" in out and "(bonmin, 2 samples" in out


def test_progress_bar_unless_quiet(tmp_path):
    args = ["build-dataset", "--problem", "lq", "--samples", "2", "--horizons", "1-2", "--workers", "1"]
    loud = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "a")])
    assert loud.exit_code == 0 and "row/s" in loud.stderr and "100%" in loud.stderr
    quiet = CliRunner().invoke(main, ["-q", *args, "--out", str(tmp_path / "b")])
    assert quiet.exit_code == 0 and quiet.stderr == ""
    assert "median solve time [ms] per horizon" in quiet.stdout


def test_changed_reference_file_is_a_different_spec(tmp_path):
    refs = tmp_path / "refs.jsonl"
    refs.write_text(json.dumps([0.1 * i for i in range(8)]) + "\n")
    spec = {**SMALL, "samples": 2, "sampler": {"reference": {"family": "file", "path": str(refs)}}}
    build_dataset(tmp_path / "d", **spec)
    refs.write_text(json.dumps([0.2 * i for i in range(8)]) + "\n")
    with pytest.raises(DatasetError, match="reference_file_sha256"):
        build_dataset(tmp_path / "d", **spec)


def test_two_builds_on_one_directory_are_refused(tmp_path, monkeypatch):
    path = tmp_path / "d"

    def second_build_meanwhile(task):
        with pytest.raises(DatasetError, match="another build is writing to"):
            build_dataset(path, **SMALL)
        return SOLVE_PART(task)

    monkeypatch.setattr(ds_build, "solve_part", second_build_meanwhile)
    build_dataset(path, **SMALL)
    monkeypatch.undo()
    assert check_dataset(path) == []


def test_solver_options_from_python_and_cli_are_one_spec(tmp_path):
    path = tmp_path / "d"
    build_dataset(path, **{**SMALL, "samples": 2, "solver_options": {"tol": 1e-9}})
    res = CliRunner().invoke(
        main,
        [
            "-q",
            "build-dataset",
            "--problem",
            "lq",
            "--samples",
            "2",
            "--horizons",
            "1-5",
            "--part-size",
            "3",
            "--workers",
            "1",
            "--solver-option",
            "tol=1e-9",
            "--out",
            str(path),
        ],
    )
    assert res.exit_code == 0, res.output
    assert (
        json.loads((path / "dataset.json").read_text())["spec"]["solvers"][0]["resolved"]["ipopt.tol"] == 1e-9
    )
