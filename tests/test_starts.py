"""Structured starts: a certified local optimum is not kept as a label when a better one exists.

Planted defects: a double well whose cold start ends in the shallower well; cart-pole points
where one cold start is certified at a worse local optimum (found with the default sampler,
seed 0); and datasets built with one start and no horizon comparison, which the dataset check
and the data Bellman check must flag. The better optima are confirmed by an independent
single-shooting ipopt and by the problem's own numpy cost.
"""

import dataclasses
import json
from pathlib import Path

import casadi
import numpy as np
import pytest
from click.testing import CliRunner
from harness.solvers import Starts, get_solver
from harness.solvers.starts import MultistartSolver, horizon_inconsistencies

from harness.checks.data_bellman import check_dataset_bellman
from harness.cli import main
from harness.dataset import build_dataset, check_dataset, describe, load_dataset
from harness.problems import Params, Problem, get_problem
from harness.sampling import make_sampler


@dataclasses.dataclass(frozen=True)
class WellParams(Params):
    tilt: float = 0.3


class DoubleWell(Problem):
    """x+ = x + u, l = (x^2 - 1)^2 + tilt x + 0.01 u^2: two wells, the one at x = -1 is deeper."""

    name, n_x, n_u = "double-well", 1, 1
    state_names = ("x",)
    x0_low, x0_high = np.array([-1.0]), np.array([1.0])

    def __init__(self, params=None):
        super().__init__(params or WellParams())

    dt = property(lambda self: 1.0)
    u_max = property(lambda self: np.array([2.0]))

    def step(self, x, u, ops):
        return x + u

    def utility(self, x_next, r, u, ops):
        return (x_next**2 - 1.0) ** 2 + self.params.tilt * x_next + 0.01 * u**2


def shooting_oracle(pb, x0, ref, n, shares=(0.5, 0.5 + 30 / 160, 0.5 - 30 / 160, 0.0, 1.0, 0.25, 0.75)):
    """Independent: single-shooting ipopt (MX, its own loop) from constant controls (0 and +-30 N on
    cart-pole among them); the best cost by the problem's numpy cost of the controls it returns."""
    u = casadi.MX.sym("u", pb.n_u, n)
    x, cost = casadi.DM(x0), 0
    for k in range(n):
        x = pb.casadi_step(x, u[:, k])
        cost += pb.casadi_utility(x, ref[k], u[:, k])
    fn = casadi.nlpsol(
        "oracle", "ipopt", {"x": casadi.vec(u), "f": cost},
        {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-10},
    )  # fmt: skip
    best = np.inf
    for share in shares:
        level = pb.u_min + share * (pb.u_max - pb.u_min)
        out = fn(x0=np.tile(level, n), lbx=np.tile(pb.u_min, n), ubx=np.tile(pb.u_max, n))
        if fn.stats()["success"]:
            u_best = np.clip(np.reshape(np.array(out["x"]), (n, pb.n_u)), pb.u_min, pb.u_max)  # ipopt relaxes
            best = min(best, float(pb.cost(x0, u_best, ref[:n])))
    return best


@pytest.fixture(scope="module")
def cartpole():
    pb = get_problem("cartpole")
    x0, ref = make_sampler(pb, None, n_ref=15).sample(0, np.arange(12))
    return pb, x0, ref


def test_the_double_well_is_labelled_at_its_deeper_well():
    pb = DoubleWell()
    x0, ref = np.array([0.9]), np.zeros((1, 1))
    one = get_solver("ipopt", pb, starts=None).solve(x0, ref, 1)
    assert one.certified and one.x[1, 0] > 0.5  # the planted defect: the cold start's local optimum
    best = get_solver("ipopt", pb).solve(x0, ref, 1)
    assert best.certified and best.x[1, 0] < -0.5 and best.cost < one.cost - 0.1
    assert best.search.tried > 1 and best.search.start != "cold" and best.search.gap > 0.1


def test_solve_reports_the_starts_and_the_first_certified_start_is_still_available():
    args = ["solve", "--problem", "tests.test_starts:DoubleWell", "--x0", "0.9", "--ref", "0", "--json"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    (record,) = json.loads(res.output)
    assert record["verdict"] == "optimal" and record["start_gap"] > 0.1 and record["starts"] > 1
    assert record["x"][1][0] < -0.5
    one = CliRunner().invoke(main, [*args, "--starts", "first"])
    (single,) = json.loads(one.output)
    assert single["x"][1][0] > 0.5 and single["starts"] == 1 and single["start"] == "cold"
    table = CliRunner().invoke(main, args[:-1])
    assert "certified locally optimal" in table.output and "best start" in table.output


@pytest.mark.parametrize("i, n", [(1, 11), (3, 13), (3, 14), (7, 12), (7, 13), (9, 12)])
def test_cartpole_labels_are_no_worse_than_independent_single_shooting(cartpole, i, n):
    pb, x0, ref = cartpole
    one = get_solver("ipopt", pb, starts=None).solve(x0[i], ref[i], n)
    oracle = shooting_oracle(pb, x0[i], ref[i], n)
    assert one.certified and one.cost > oracle * (1 + 1e-3)  # one start: a worse local optimum
    best = get_solver("ipopt", pb).solve(x0[i], ref[i], n)
    assert best.certified and best.cost <= oracle * (1 + 1e-8)
    assert abs(float(pb.cost(x0[i], best.u, ref[i, :n])) - best.cost) <= 1e-9 * best.cost


def test_a_convex_problem_keeps_one_start_unless_it_fails(lq):
    sol = get_solver("ipopt", lq).solve(np.array([0.1, 0, 0, 0]), np.full((3, 1), 0.5), 3)
    assert sol.certified and sol.search.tried == 1 and sol.search.gap == 0.0


def test_neighbouring_horizons_expose_a_local_optimum(cartpole):
    pb, x0, ref = cartpole
    one = get_solver("ipopt", pb, starts=None)
    labels = {n: one.solve(x0[3], ref[3], n) for n in (13, 14, 15)}
    u = {n: s.u[None] for n, s in labels.items()}
    cost = {n: np.array([s.cost]) for n, s in labels.items()}
    found = horizon_inconsistencies(pb, x0[3:4], ref[3:4], u, cost)
    assert [(inc.horizon, inc.source) for inc in found] == [(14, 15)]
    for inc in found:  # the better sequence is real: the problem's own cost of it
        assert float(pb.cost(x0[3], inc.u, ref[3, : inc.horizon])) == pytest.approx(inc.bound, rel=1e-12)
        assert inc.bound < inc.cost
    best = get_solver("ipopt", pb)
    good = {n: best.solve(x0[3], ref[3], n) for n in (13, 14, 15)}
    assert not horizon_inconsistencies(
        pb, x0[3:4], ref[3:4], {n: s.u[None] for n, s in good.items()}, {n: [s.cost] for n, s in good.items()}
    )


@pytest.fixture(scope="module")
def one_start_data(tmp_path_factory, cartpole):
    """A cart-pole dataset labelled with one start and no horizon comparison: local optima planted."""
    import harness.dataset.worker as worker

    pb, x0, ref = cartpole
    out = tmp_path_factory.mktemp("one-start") / "data"
    points = out.parent / "points.jsonl"
    points.write_text(
        "".join(json.dumps({"x0": x0[i].tolist(), "ref": ref[i].tolist()}) + "\n" for i in (1, 3))
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Starts, "default", classmethod(lambda cls, problem: cls(exhaustive=False)))
        mp.setattr(worker, "horizon_inconsistencies", lambda *a, **k: [])
        build_dataset(
            out, problem="cartpole", points=points, horizons=range(10, 15), workers=1, progress=False
        )
    return out


def test_dataset_check_flags_labels_a_neighbouring_horizon_beats(one_start_data):
    found = [line for line in check_dataset(one_start_data) if line.startswith("local optimum")]
    assert any("sample 0, horizon 11" in line and "horizon-12 solution" in line for line in found), found


def test_the_data_bellman_check_counts_local_optima(one_start_data):
    result = check_dataset_bellman(load_dataset(one_start_data), 1, 1e-3, workers=1, progress=False)
    counted = {h["N"]: h["local_optima"] for h in result["horizons"]}
    assert counted[11] >= 1 and not result["passed"]


def test_a_default_build_labels_no_local_optimum_and_records_its_starts(tmp_path, cartpole):
    pb, x0, ref = cartpole
    points = tmp_path / "points.jsonl"
    points.write_text(
        "".join(json.dumps({"x0": x0[i].tolist(), "ref": ref[i].tolist()}) + "\n" for i in (1, 3))
    )
    build_dataset(
        tmp_path / "d", problem="cartpole", points=points, horizons=range(10, 15), workers=1, progress=False
    )
    assert check_dataset(tmp_path / "d") == []
    summary = describe(tmp_path / "d")
    assert summary["local_optima"] == {"ipopt": 0} and summary["improved_by_starts"]["ipopt"]["rows"] >= 2
    data = load_dataset(tmp_path / "d")
    for i, n in ((0, 11), (1, 13), (1, 14)):
        assert data.cost[n][i] <= shooting_oracle(pb, x0[(1, 3)[i]], ref[(1, 3)[i]], n) * (1 + 1e-8)


def test_a_build_re_solves_a_label_from_the_neighbour_that_beats_it(cartpole):
    """Horizon comparison alone (one start each): the N+1 solution's first N controls win."""
    import harness.dataset.worker as worker

    pb, x0, ref = cartpole
    solver = MultistartSolver(get_solver("ipopt", pb, starts=None), pb, Starts(exhaustive=False))
    sols = worker.solve_point(solver, pb, x0[1], ref[1], [11, 12])
    assert sols[11].search.start == "N=12" and sols[11].search.tried == 2
    assert sols[11].cost <= shooting_oracle(pb, x0[1], ref[1], 11) * (1 + 1e-8)


def test_the_closed_loop_mpc_solves_from_the_starts(cartpole):
    from harness.simulation import MPCController

    pb, x0, ref = cartpole
    solver = get_solver("ipopt", pb)
    asked = []
    plain = solver.starts
    solver.starts = lambda x, n, warm: (
        asked.append([name for name, _ in plain(x, n, warm)]) or plain(x, n, warm)
    )
    mpc = MPCController(solver)
    mpc.control(0, x0[1:2], ref[1:2, :11])
    mpc.control(1, x0[1:2], ref[1:2, :11])
    assert asked[0][0] == "cold" and asked[1][:2] == ["warm", "cold"]  # the shifted solution first
    assert all(s.search.tried > 1 for s in mpc.solutions)


def test_a_stored_spec_with_other_starts_is_refused(tmp_path, lq):
    from harness.dataset.store import MANIFEST, starts_problem

    assert starts_problem(Starts(exhaustive=True).spec()) is None
    assert "levels" in starts_problem({**Starts(exhaustive=True).spec(), "levels": [0.5]})
    assert "random" in starts_problem({**Starts(exhaustive=True).spec(), "random": 10**6})
    build_dataset(tmp_path / "d", problem="lq", samples=2, horizons=[1], workers=1, progress=False)
    path = tmp_path / "d" / MANIFEST
    manifest = json.loads(path.read_text())
    manifest["spec"]["starts"]["random"] = -1
    path.write_text(json.dumps(manifest))
    res = CliRunner().invoke(main, ["dataset", "check", str(tmp_path / "d")])
    assert res.exit_code == 2 and "spec.starts" in res.output


def _edit_part(path, edit):
    """Rewrite part 0 with ``edit(rows)`` applied (metadata kept) and its hash in the manifest."""
    import hashlib

    import pyarrow as pa
    import pyarrow.parquet as pq

    from harness.dataset.store import MANIFEST, part_name

    file = path / part_name(0)
    table = pq.read_table(file)
    rows = table.to_pylist()
    edit(rows)
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), file)
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["parts"][part_name(0)]["sha256"] = hashlib.sha256(file.read_bytes()).hexdigest()
    (path / MANIFEST).write_text(json.dumps(manifest))


@pytest.fixture
def lq_copy(tmp_path_factory, tmp_path):
    import shutil

    built = tmp_path_factory.getbasetemp() / "lq-starts"
    if not built.exists():
        build_dataset(built, problem="lq", samples=3, horizons=[1, 2], workers=1, progress=False)
    return Path(shutil.copytree(built, tmp_path / "d"))


def test_a_manifest_that_claims_other_starts_than_its_parts_is_refused(lq_copy):
    from harness.dataset.store import MANIFEST

    manifest = json.loads((lq_copy / MANIFEST).read_text())
    manifest["spec"]["starts"]["exhaustive"] = True  # lq is convex: its rows were found with retries
    (lq_copy / MANIFEST).write_text(json.dumps(manifest))
    (line,) = check_dataset(lq_copy)
    assert "its rows were found from starts" in line and '"exhaustive": false' in line


@pytest.mark.parametrize(
    "column, value, said",
    [
        ("starts", -500, "fewer than spec.starts allows"),
        ("start", "", "does not name the start"),
        ("start_gap", float("inf"), "infinite or negative"),
        ("start_gap", -3.0, "infinite or negative"),
    ],
)
def test_a_row_s_record_of_its_starts_is_validated(lq_copy, column, value, said):
    _edit_part(lq_copy, lambda rows: rows[0].update({column: value}))
    (line,) = check_dataset(lq_copy)
    assert said in line
    with pytest.raises(Exception, match=said):
        load_dataset(lq_copy)


def test_a_local_optimum_flag_no_neighbour_supports_is_reported(lq_copy):
    _edit_part(lq_copy, lambda rows: rows[1].update({"local_optimum": True}))
    (line,) = check_dataset(lq_copy)
    assert "flagged as a local optimum, but no neighbouring horizon's solution beats it" in line


def test_a_load_leaves_out_a_label_a_neighbouring_horizon_beats(one_start_data):
    data = load_dataset(one_start_data)  # its flags say nothing: the load finds it itself
    assert not data.success[11][0] and data.local_optimum[11][0] and np.isnan(data.cost[11][0])
    assert data.success[12][0]
