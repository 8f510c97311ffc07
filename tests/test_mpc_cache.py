"""The exact-MPC closed-loop cache: reused when everything it depends on is the same, solved
again when anything differs or a stored part is damaged, and inspectable with `harness dataset`."""

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from harness import mpc_cache, verify
from harness.cli import main
from harness.problems import get_problem

#: two policies of the double integrator with different controls
OTHER = "tests.policies_for_tests:full_throttle"
SECOND = "solver:ipopt"
SETTINGS = {"cycles": [3, 5], "steps": 12, "initial_states": 2, "workers": 1, "progress": False}


def run(out: Path, policy: str = OTHER, problem: str = "double_integrator", **settings):
    merged = {**SETTINGS, "problem": problem, **settings}
    return verify(policy, None, ["closed_loop"], out, **merged)


def mpc_rows(report) -> list[tuple[int, float, int]]:
    rows = report.sections["closed_loop"].details["cycles"]
    return [(row["c"], row["L_mpc_mean"], row["mpc_failed_solves"]) for row in rows]


def test_second_verify_of_another_policy_solves_no_mpc_and_gets_identical_results(tmp_path, solved):
    first = run(tmp_path / "a", policy=OTHER, mpc_cache=tmp_path / "cache")
    second = run(tmp_path / "b", policy=SECOND, mpc_cache=tmp_path / "cache")
    assert solved == [[3, 5]]  # the first run solved both c; the second solved nothing
    assert mpc_rows(first) == mpc_rows(second)
    a = np.load(tmp_path / "a" / "closed_loop_trajectories.npz")
    b = np.load(tmp_path / "b" / "closed_loop_trajectories.npz")
    assert np.array_equal(a["x_mpc"], b["x_mpc"]) and np.array_equal(a["u_mpc"], b["u_mpc"])
    assert not np.array_equal(a["u_policy"], b["u_policy"])  # two policies really were compared
    (entry,) = mpc_cache.entries(tmp_path / "cache")
    assert second.sections["closed_loop"].details["mpc_source"] == {f"cache {entry}": [3, 5]}
    assert first.sections["closed_loop"].details["mpc_source"] == {"solved": [3, 5]}


@pytest.mark.parametrize(
    "change",
    [
        {"steps": 13},
        {"seed": 2},  # other initial states
        {"reference": "constant:value=0.5"},
        {"mpc_options": {"tol": 1e-9}},
        {"plants": ("double_integrator:dt=0.11",)},
    ],
    ids=["steps", "initial-states", "reference", "solver-options", "plant"],
)
def test_any_changed_input_solves_again(tmp_path, solved, change):
    base = {**SETTINGS, "problem": "double_integrator", "mpc_cache": tmp_path / "cache"}
    base["plants"] = ("double_integrator:dt=0.12",)
    checks = ["plant"] if "plants" in change else ["closed_loop"]
    verify(OTHER, None, checks, tmp_path / "a", **base)
    before = len(solved)
    verify(OTHER, None, checks, tmp_path / "b", **{**base, **change})
    assert len(solved) > before, f"{change} reused closed loops made with other inputs"


def test_a_new_cycle_count_solves_only_that_one(tmp_path, solved):
    run(tmp_path / "a", policy=OTHER, mpc_cache=tmp_path / "cache", cycles=[3])
    run(tmp_path / "b", policy=OTHER, mpc_cache=tmp_path / "cache", cycles=[3, 5])
    assert solved == [[3], [5]]


def test_a_damaged_part_is_solved_again_with_a_warning_and_the_same_result(tmp_path, solved, caplog):
    first = run(tmp_path / "a", policy=OTHER, mpc_cache=tmp_path / "cache")
    (entry,) = mpc_cache.entries(tmp_path / "cache")
    part = entry / mpc_cache.part_name(5)
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        second = run(tmp_path / "b", policy=OTHER, mpc_cache=tmp_path / "cache")
    assert solved == [[3, 5], [5]]
    assert "does not match the manifest" in caplog.text
    assert mpc_rows(first) == mpc_rows(second)
    assert mpc_cache.check_entry(entry) == []  # the part was stored again, intact


def test_an_edited_manifest_is_ignored_not_trusted(tmp_path, solved):
    run(tmp_path / "a", policy=OTHER, mpc_cache=tmp_path / "cache")
    (entry,) = mpc_cache.entries(tmp_path / "cache")
    manifest = json.loads((entry / mpc_cache.MANIFEST).read_text())
    manifest["spec"]["steps"] = 99  # the key no longer hashes the spec
    (entry / mpc_cache.MANIFEST).write_text(json.dumps(manifest))
    run(tmp_path / "b", policy=OTHER, mpc_cache=tmp_path / "cache")
    assert solved == [[3, 5], [3, 5]]


def test_a_stored_part_for_another_reference_window_is_not_used(tmp_path):
    pb = get_problem("double_integrator")
    cache = mpc_cache.ClosedLoopCache(tmp_path)
    spec = mpc_cache.closed_loop_spec(pb.spec, "model", np.zeros((1, pb.n_x)), "ref", 2, "ipopt", {})
    x, u = np.zeros((1, 3, pb.n_x)), np.zeros((1, 2, pb.n_u))
    runs = mpc_cache.Runs(x, u, np.zeros(1), np.zeros(1, int), [["optimal"] * 2])
    cache.save(spec, 1, np.zeros((3, 1)), runs)
    assert cache.load(spec, 1, np.zeros((3, 1)), pb.n_x, pb.n_u) is not None
    assert cache.load(spec, 1, np.ones((3, 1)), pb.n_x, pb.n_u) is None


def test_no_mpc_cache_stores_nothing(tmp_path, solved):
    run(tmp_path / "a", policy=OTHER, mpc_cache=False)
    run(tmp_path / "b", policy=OTHER, mpc_cache=False)
    assert solved == [[3, 5], [3, 5]]
    assert mpc_cache.entries(mpc_cache.default_root()) == []


def test_an_unwritable_cache_warns_and_verify_still_runs(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.WARNING):
        report = run(tmp_path / "a", policy=OTHER, mpc_cache=blocker)
    assert report.complete
    assert "cannot write the closed-loop cache" in caplog.text


def test_the_default_cache_is_used_and_the_dataset_commands_inspect_and_clear_it(tmp_path):
    cli = CliRunner()
    args = ["verify", "--policy", OTHER, "--problem", "double_integrator", "--checks", "closed_loop",
            "--cycles", "3", "--steps", "12", "--initial-states", "2", "--workers", "1", "--out"]  # fmt: skip
    assert cli.invoke(main, [*args, str(tmp_path / "a")]).exit_code in (0, 1)
    listed = cli.invoke(main, ["dataset", "cache", "list"])
    assert listed.exit_code == 0 and "double_integrator plant=model ipopt K=2 steps=12 c=3" in listed.output
    (entry,) = mpc_cache.entries(mpc_cache.default_root())
    info = cli.invoke(main, ["dataset", "info", str(entry)])
    assert info.exit_code == 0 and "2 initial states" in info.output
    assert cli.invoke(main, ["dataset", "check", str(entry)]).exit_code == 0
    (entry / mpc_cache.part_name(3)).write_bytes(b"junk")
    damaged = cli.invoke(main, ["dataset", "check", str(entry)])
    assert damaged.exit_code == 1 and "does not match the manifest" in damaged.output
    cleared = cli.invoke(main, ["dataset", "cache", "clear"])
    assert cleared.exit_code == 0 and "deleted 1" in cleared.output
    assert mpc_cache.entries(mpc_cache.default_root()) == []


def test_contradicting_cache_options_are_a_one_line_error(tmp_path):
    args = [
        "verify",
        "--policy",
        OTHER,
        "--mpc-cache",
        str(tmp_path),
        "--no-mpc-cache",
        "--out",
        str(tmp_path),
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 2 and "contradict" in result.output
