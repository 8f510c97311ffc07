"""Caches and manifests are checked the way they are used: `dataset cache clear` deletes only the
entries the harness wrote, `dataset check` refuses what load refuses, a closed-loop cache part
whose states do not follow from its controls is solved again, never used, and a damaged
benchmark entry or cache entry is one line and exit code 2, never dropped or a traceback."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from harness import mpc_cache, verify
from harness.cli import main
from harness.dataset import DatasetError, build_dataset, check_dataset, load_dataset
from harness.problems import get_problem
from harness.sampling import parse_reference
from harness.simulation import closed_loop_cost, reference_values
from tests.test_trust_data import cli, one_line_error

# -- closed-loop cache entries, made without solving ------------------------------------------------
PB = get_problem("double_integrator")
STEPS, C = 4, 2


def stored(root: Path, seed: int = 0, plant: str = "model"):
    """A consistent cache entry under ``root``: states rolled out from random controls, L from them."""
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-0.5, 0.5, (2, PB.n_x))
    u = rng.uniform(PB.u_min, PB.u_max, (2, STEPS, PB.n_u))
    x = PB.rollout(x0, u)
    reference = f"sine:amplitude={1 + seed},period=5"
    r = reference_values(parse_reference(reference, PB.n_r)[0], PB.dt, STEPS + C)
    spec = mpc_cache.closed_loop_spec(PB.spec, plant, x0, reference, STEPS, "ipopt", {})
    runs = mpc_cache.Runs(x, u, closed_loop_cost(PB, x, u, r), np.zeros(2, int), [["optimal"] * STEPS] * 2)
    cache = mpc_cache.ClosedLoopCache(root)
    cache.save(spec, C, r, runs)
    return cache, spec, r, runs


def rewrite_part(entry: Path, c: int, edit) -> None:
    """Edit a stored part's columns and recompute its hash in the manifest (what an attacker can do)."""
    name = mpc_cache.part_name(c)
    table = pq.read_table(entry / name)
    columns = {k: table[k].to_pylist() for k in table.column_names}
    edit(columns)
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table(columns, schema=mpc_cache.SCHEMA), sink)
    data = sink.getvalue().to_pybytes()
    (entry / name).write_bytes(data)
    manifest = json.loads((entry / mpc_cache.MANIFEST).read_text())
    manifest["parts"][name]["sha256"] = hashlib.sha256(data).hexdigest()
    (entry / mpc_cache.MANIFEST).write_text(json.dumps(manifest))


def edit_manifest(entry: Path, edit) -> None:
    manifest = json.loads((entry / mpc_cache.MANIFEST).read_text())
    edit(manifest)
    (entry / mpc_cache.MANIFEST).write_text(json.dumps(manifest))


def scaled_states(columns, factor=1.5):
    """Every state but the initial one scaled (the initial states are checked on their own)."""
    columns["x"] = [row[: PB.n_x] + [v * factor for v in row[PB.n_x :]] for row in columns["x"]]


def recomputed_cost(r):
    """The cost column made to match the edited states (so only a re-simulation finds the edit)."""

    def edit(columns):
        x = np.asarray(columns["x"]).reshape(2, STEPS + 1, PB.n_x)
        u = np.asarray(columns["u"]).reshape(2, STEPS, PB.n_u)
        columns["cost"] = closed_loop_cost(PB, x, u, r).tolist()

    return edit


# -- `dataset cache clear` deletes only what the harness wrote -------------------------------------


@pytest.fixture
def cache_root(tmp_path):
    """A cache with one real entry and, beside it, folders and links the harness did not write."""
    root = tmp_path / "cache"
    _, spec, _, _ = stored(root)
    base = mpc_cache.closed_loops_dir(root)
    real = base / mpc_cache.spec_key(spec)
    # a user's folder that merely holds a file of the manifest's name
    (base / "thesis").mkdir()
    (base / "thesis" / mpc_cache.MANIFEST).write_text("my notes")
    # a real entry elsewhere, linked in under a key-shaped name
    _, spec2, _, _ = stored(tmp_path / "elsewhere", seed=1)
    outside = mpc_cache.closed_loops_dir(tmp_path / "elsewhere") / mpc_cache.spec_key(spec2)
    (base / outside.name).symlink_to(outside, target_is_directory=True)
    # an entry of ours with a user's file put into it
    _, spec3, _, _ = stored(root, seed=3)
    foreign = base / mpc_cache.spec_key(spec3)
    (foreign / "keep.txt").write_text("mine")
    # an entry copied under another key's name
    copied = base / ("0" * 64)
    shutil.copytree(real, copied)
    return root, real, outside, foreign, copied


def test_clear_deletes_only_entries_the_harness_wrote(cache_root):
    root, real, outside, foreign, copied = cache_root
    base = mpc_cache.closed_loops_dir(root)
    res = cli("dataset", "cache", "clear", "--dir", root)
    assert res.exit_code == 0, (res.output, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit)
    assert not real.exists() and "deleted 1 " in res.output
    assert (base / "thesis" / mpc_cache.MANIFEST).read_text() == "my notes"
    assert (base / outside.name).is_symlink() and (outside / mpc_cache.MANIFEST).is_file()
    assert (foreign / "keep.txt").read_text() == "mine" and (foreign / mpc_cache.MANIFEST).is_file()
    assert (copied / mpc_cache.MANIFEST).is_file()
    for skipped in ("thesis", outside.name, foreign.name, copied.name):
        assert sum(skipped in line for line in res.output.splitlines()) == 1, (skipped, res.output)


def test_clear_by_key_never_follows_a_symlinked_entry(cache_root):
    root, real, outside, _, _ = cache_root
    res = cli("dataset", "cache", "clear", "--dir", root, outside.name[:12])
    assert res.exit_code == 0, (res.output, res.exception)
    assert (outside / mpc_cache.MANIFEST).is_file() and real.exists()
    assert "deleted 0 " in res.output and "symbolic link" in res.output


@pytest.mark.parametrize("selector", ["", "..", "/", "a/b", "../x", "ABC!", " "])
def test_clear_refuses_an_empty_or_path_like_selector(cache_root, selector):
    root, real, *_ = cache_root
    line = one_line_error(cli("dataset", "cache", "clear", "--dir", root, selector))
    assert "key" in line and real.exists()


@pytest.mark.parametrize("command", ["clear", "list"])
def test_a_cache_root_that_is_a_file_or_a_symlink_is_one_line(tmp_path, command):
    stored(tmp_path / "real")
    (tmp_path / "link").symlink_to(tmp_path / "real", target_is_directory=True)
    assert "symbolic link" in one_line_error(cli("dataset", "cache", command, "--dir", tmp_path / "link"))
    inner = tmp_path / "inner"
    inner.mkdir()
    (inner / "closed-loops").symlink_to(mpc_cache.closed_loops_dir(tmp_path / "real"))
    assert "symbolic link" in one_line_error(cli("dataset", "cache", command, "--dir", inner))
    (tmp_path / "file").write_text("x")
    assert "not a directory" in one_line_error(cli("dataset", "cache", command, "--dir", tmp_path / "file"))
    assert mpc_cache.entries(tmp_path / "real")  # nothing deleted through the links


# -- `dataset cache list` lists the good entries and reports the bad ones -----------------------


def test_cache_list_reports_a_malformed_entry_and_lists_the_rest(cache_root):
    root, real, outside, foreign, copied = cache_root
    broken = mpc_cache.closed_loops_dir(root) / ("f" * 64)
    shutil.copytree(real, broken)
    (broken / mpc_cache.MANIFEST).write_text("{not json")
    res = cli("dataset", "cache", "list", "--dir", root)
    assert res.exit_code == 0, (res.output, res.exception)
    assert res.exception is None or isinstance(res.exception, SystemExit)
    lines = res.output.strip().splitlines()
    assert sum(real.name[:16] in line and "double_integrator" in line for line in lines) == 1
    for bad in (broken.name, "thesis", outside.name, foreign.name, copied.name):
        assert sum(bad in line for line in lines) == 1, (bad, res.output)
    listed = CliRunner().invoke(main, ["dataset", "cache", "list", "--json", "--dir", root]).stdout
    assert [e["key"] for e in json.loads(listed)] == [real.name]


# -- `dataset info` of an entry with damaged part metadata --------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [("rows", None), ("mean_cost", "low"), ("seconds", None), ("failures", -1), ("rows", 99)],
)
def test_info_of_an_entry_with_damaged_part_metadata_is_one_line(tmp_path, field, value, caplog):
    cache, spec, r, _ = stored(tmp_path)
    entry = cache.entry(spec)
    edit_manifest(entry, put("parts", mpc_cache.part_name(C), field, value))
    line = one_line_error(cli("dataset", "info", entry))
    assert field in line
    with caplog.at_level(logging.WARNING):  # and verify ignores it instead of failing on it
        assert cache.load(spec, C, r, PB.n_x, PB.n_u) is None
    assert field in caplog.text


# -- a closed-loop part is used only if its states follow from its controls -------------------


def test_an_intact_part_is_used(tmp_path):
    cache, spec, r, runs = stored(tmp_path)
    loaded = cache.load(spec, C, r, PB.n_x, PB.n_u)
    assert loaded is not None and np.array_equal(loaded.x, runs.x) and np.array_equal(loaded.u, runs.u)
    assert mpc_cache.check_entry(cache.entry(spec)) == []


def _nan_state(columns, r):
    columns["x"][1][5] = float("nan")


def _inf_control(columns, r):
    columns["u"][0][1] = float("inf")


def _halved_cost(columns, r):
    columns["cost"] = [v * 0.5 for v in columns["cost"]]


def _scaled(factor, cost_too=True):
    def edit(columns, r):
        scaled_states(columns, factor)
        if cost_too:
            recomputed_cost(r)(columns)

    return edit


@pytest.mark.parametrize(
    "edit, why",
    [
        (_scaled(1.5), "do not follow from the controls"),
        (_scaled(1 + 1e-6), "do not follow"),
        (_scaled(1.5, cost_too=False), "do not follow"),
        (_nan_state, "not finite"),
        (_inf_control, "not finite"),
        (_halved_cost, "cost"),
    ],
    ids=["scaled-x-and-cost", "slightly-scaled", "scaled-x", "nan-x", "inf-u", "halved-cost"],
)
def test_a_rehashed_part_with_edited_states_is_a_miss_with_a_warning(tmp_path, caplog, edit, why):
    cache, spec, r, _ = stored(tmp_path)
    entry = cache.entry(spec)
    rewrite_part(entry, C, lambda columns: edit(columns, r))
    with caplog.at_level(logging.WARNING):
        assert cache.load(spec, C, r, PB.n_x, PB.n_u) is None
    assert why in caplog.text and "solving those closed loops again" in caplog.text
    (problem,) = mpc_cache.check_entry(entry)  # `dataset check` runs the same validation
    assert problem.startswith(mpc_cache.part_name(C)) and why in problem
    assert cli("dataset", "check", entry).exit_code == 1


def test_a_part_rolled_out_from_other_initial_states_is_a_miss(tmp_path, caplog):
    cache, spec, r, runs = stored(tmp_path)
    other = runs.x[:, :1] + 0.25
    x = PB.rollout(other[:, 0], runs.u)

    def edit(columns):
        columns["x"] = [row.ravel().tolist() for row in x]
        columns["cost"] = closed_loop_cost(PB, x, runs.u, r).tolist()

    rewrite_part(cache.entry(spec), C, edit)
    with caplog.at_level(logging.WARNING):
        assert cache.load(spec, C, r, PB.n_x, PB.n_u) is None
    assert "initial states" in caplog.text


def test_a_part_for_another_plant_is_a_miss(tmp_path, caplog):
    """The states must follow from the controls through the entry's plant, not the model's step."""
    plant = "double_integrator:dt=0.2"
    cache, spec, r, _ = stored(tmp_path, plant=plant)  # rolled out with the model (dt = 0.1)
    with caplog.at_level(logging.WARNING):
        assert cache.load(spec, C, r, PB.n_x, PB.n_u) is None
    assert "do not follow" in caplog.text


def test_non_finite_closed_loops_are_not_stored(tmp_path):
    cache, spec, r, runs = stored(tmp_path)
    runs.x[0, 2, 0] = np.nan
    cache.save(spec, C + 1, r, runs)
    manifest = mpc_cache.read_manifest(cache.entry(spec))
    assert list(manifest["parts"]) == [mpc_cache.part_name(C)]


@pytest.mark.parametrize("states", ["scaled", "nan"])
def test_verify_solves_a_tampered_part_again_and_gets_the_true_cost(tmp_path, solved, caplog, states):
    settings = {"cycles": [3, 5], "steps": 12, "initial_states": 2, "workers": 1, "progress": False}
    settings.update(problem="double_integrator", mpc_cache=tmp_path / "cache")
    policy = "tests.policies_for_tests:full_throttle"
    first = verify(policy, None, ["closed_loop"], tmp_path / "a", **settings)
    (entry,) = mpc_cache.entries(tmp_path / "cache")

    def edit(columns):
        if states == "scaled":
            scaled_states(columns, 3.0)
        else:
            columns["x"][0][4] = float("nan")

    rewrite_part(entry, 5, edit)
    with caplog.at_level(logging.WARNING):
        second = verify(policy, None, ["closed_loop"], tmp_path / "b", **settings)
    assert solved == [[3, 5], [5]] and "solving those closed loops again" in caplog.text

    def rows(report):
        return [(row["c"], row["L_mpc_mean"]) for row in report.sections["closed_loop"].details["cycles"]]

    assert rows(second) == rows(first)


# -- `dataset check` refuses what load (and so verify) refuses ----------------------------------
PART0, PART1 = "parts/part-00000.parquet", "parts/part-00001.parquet"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    path = tmp_path_factory.mktemp("trust-caches") / "lq"
    build_dataset(path, "lq", horizons=range(1, 3), samples=4, part_size=2, workers=1, progress=False)
    return path


@pytest.fixture
def data(built, tmp_path):
    return Path(shutil.copytree(built, tmp_path / "data"))


def manifest_edit(path: Path, edit) -> None:
    m = json.loads((path / "dataset.json").read_text())
    edit(m)
    (path / "dataset.json").write_text(json.dumps(m))


def test_an_intact_dataset_passes_check_and_loads(data):
    assert check_dataset(data) == []
    assert load_dataset(data).u[2].shape == (4, 2, 1)
    assert cli("dataset", "check", data).exit_code == 0


def put(*path_and_value):
    """An edit of the manifest: ``put("spec", "samples", 3)`` sets ``m["spec"]["samples"] = 3``."""
    *path, key, value = path_and_value

    def edit(m):
        for step in path:
            m = m[step]
        m[key] = value

    return edit


def _drop_part(m):
    del m["parts"][PART1]
    m["rows"] = 4


def _part_rows(m):
    m["parts"][PART0]["rows"], m["rows"] = 3, 7


EDITS = {
    "horizons-beyond-the-rows": (put("spec", "horizons", [1, 2, 3]), "horizon 3"),
    "horizon-not-in-the-spec": (put("spec", "horizons", [2]), "horizon 1"),
    "problem-params": (put("spec", "problem", "params", "mass", 2500.0), "dynamics"),
    "problem-weight": (put("spec", "problem", "params", "w_u", 20.0), "cost"),
    "problem-bounds": (put("spec", "problem", "params", "u_max", 1e-3), "bounds"),
    "other-problem": (put("spec", "problem", {"name": "vehicle"}), "dynamics"),
    "problem-of-other-dimensions": (put("spec", "problem", {"name": "cstr"}), "fit"),
    "problem-of-the-same-dimensions": (put("spec", "problem", {"name": "cartpole"}), "dynamics"),
    "solver-renamed": (put("spec", "solvers", 0, "name", "fatrop"), "solver"),
    "fewer-samples": (put("spec", "samples", 3), "sample"),
    "part-rows": (_part_rows, "rows"),
    "part-samples": (put("parts", PART0, "samples", [0, 0]), "samples"),
    "part-failures": (put("parts", PART0, "failures", 2), "failures"),
    "complete-with-a-part-unlisted": (_drop_part, "complete"),
    "total-rows": (put("rows", 80), "rows"),
}


@pytest.mark.parametrize("name", list(EDITS))
def test_check_refuses_what_load_refuses(data, name):
    edit, why = EDITS[name]
    manifest_edit(data, edit)
    with pytest.raises(DatasetError) as refused:
        load_dataset(data)
    try:
        problems = check_dataset(data)
    except DatasetError as err:  # a manifest that contradicts itself: not a dataset at all
        problems = [str(err)]
    assert problems and why in " ".join(problems), problems
    assert why in str(refused.value)
    res = cli("dataset", "check", data)
    assert res.exit_code in (1, 2) and "OK" not in res.output, res.output


def test_a_row_of_a_part_rewritten_with_its_hash_is_refused(data):
    """A row's states must be the rollout of its controls (re-simulated on load and on check)."""
    table = pq.read_table(data / PART0)
    columns = {k: table[k].to_pylist() for k in table.column_names}
    columns["x"][1] = [[v * 1.01 for v in step] for step in columns["x"][1]]
    sink = pa.BufferOutputStream()
    pq.write_table(pa.table(columns, schema=table.schema), sink)
    blob = sink.getvalue().to_pybytes()
    (data / PART0).write_bytes(blob)
    manifest_edit(data, lambda m: m["parts"][PART0].__setitem__("sha256", hashlib.sha256(blob).hexdigest()))
    with pytest.raises(DatasetError, match="dynamics"):
        load_dataset(data)
    assert any(p.startswith(PART0) and "dynamics" in p for p in check_dataset(data))


# -- `bench --from-json` refuses a damaged entry ----------------------------------------------


def entry(name="solver-ipopt", median=2e-3, kind="solver", **info):
    stats = {"median": median, "q1": 0.9 * median, "q3": 1.1 * median, "min": 0.8 * median}
    stats.update(max=3 * median, rounds=10, iterations=1)
    extra = {"kind": kind, "backend": "ipopt", "start": "warm", "N": 15, **info}
    return {"name": name, "extra_info": extra, "stats": stats}


def closed_entry(**info):
    record = entry("closed-ipopt", kind="closed_loop")
    record["extra_info"].update(step_median_s=1e-3, step_p99_s=2e-3, step_max_s=3e-3, L_mean=1.0, L=[1.0])
    record["extra_info"].update(info)
    return record


def bench_json(tmp_path, *entries):
    path = tmp_path / "run.json"
    path.write_text(json.dumps({"machine_info": {"cpu_count": 2}, "benchmarks": [entry(), *entries]}))
    return path


def test_a_clean_benchmark_json_is_reported(tmp_path):
    res = cli("bench", "--from-json", bench_json(tmp_path, closed_entry()), "--out", tmp_path / "out")
    assert res.exit_code == 0, res.output
    assert "## Closed loop at N = c = 15" in (tmp_path / "out" / "timing.md").read_text()


def _without(key):
    record = entry("damaged")
    del record["stats"][key]
    return record


@pytest.mark.parametrize(
    "damaged, why",
    [
        (entry("damaged", median=0.0), "median"),
        (entry("damaged", median=-1e-3), "median"),
        ({**entry("damaged"), "stats": {**entry()["stats"], "median": float("nan")}}, "median"),
        ({**entry("damaged"), "stats": {**entry()["stats"], "median": "fast"}}, "median"),
        ({**entry("damaged"), "stats": {**entry()["stats"], "q1": -1.0}}, "q1"),
        ({**entry("damaged"), "stats": {**entry()["stats"], "max": 0.0}}, "max"),
        ({**entry("damaged"), "stats": {**entry()["stats"], "rounds": 0}}, "rounds"),
        (_without("median"), "median"),
        ({"name": "damaged", "extra_info": {"kind": "solver"}, "stats": None}, "stats"),
        ({"name": "damaged", "extra_info": {"kind": "solver"}}, "stats"),
        ("damaged", "benchmarks[1] is not an object"),
        (closed_entry(step_median_s=0.0) | {"name": "damaged"}, "step_median_s"),
        (closed_entry(step_median_s=-1.0) | {"name": "damaged"}, "step_median_s"),
        (entry("damaged", kind="closed_loop"), "step_median_s"),
        (closed_entry(L_mean=float("nan")) | {"name": "damaged"}, "L_mean"),
    ],
    ids=[
        "zero-median", "negative-median", "nan-median", "string-median", "negative-q1", "zero-max",
        "no-rounds", "no-median", "null-stats", "no-stats", "not-an-object", "zero-step",
        "negative-step", "closed-loop-without-timings", "nan-L",
    ],
)  # fmt: skip
def test_a_damaged_benchmark_entry_is_one_line_not_dropped(tmp_path, damaged, why):
    out = tmp_path / "out"
    line = one_line_error(cli("bench", "--from-json", bench_json(tmp_path, damaged), "--out", out))
    assert why in line and ("'damaged'" in line or "benchmarks[1]" in line), line
    assert not (out / "timing.md").exists()


@pytest.mark.parametrize(
    "key, value",
    [("certified_rate", "100%"), ("qp_success_rate", 1.5), ("N", -1), ("N", "15"), ("batch", 0),
     ("max_du_from_optimum", float("nan")), ("identical", "no"), ("speedup", 0.0), ("workers", None),
     ("time_to_1pct_s", "soon"), ("levers", ["a"]), ("load_average", 0.5)],
)  # fmt: skip
def test_an_extra_info_value_of_the_wrong_type_is_one_line(tmp_path, key, value):
    damaged = entry("damaged")
    damaged["extra_info"][key] = value
    line = one_line_error(cli("bench", "--from-json", bench_json(tmp_path, damaged), "--out", tmp_path / "o"))
    assert f"extra_info.{key}" in line and "'damaged'" in line


@pytest.mark.parametrize(
    "machine",
    [{"cpu_count": "two"}, {"cpu_count": 0}, {"load_average": ["high"]}, {"load_average": 3.0},
     {"load_average_before": [None]}, {"versions": ["numpy"]}],
)  # fmt: skip
def test_damaged_machine_info_is_one_line(tmp_path, machine):
    path = bench_json(tmp_path)
    data = json.loads(path.read_text())
    data["machine_info"] = {"cpu_count": 2, **machine}
    path.write_text(json.dumps(data))
    line = one_line_error(cli("bench", "--from-json", path, "--out", tmp_path / "o"))
    assert f"machine_info.{next(iter(machine))}" in line
