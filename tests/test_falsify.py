"""``--checks falsify``: the search finds a planted defect that random sampling misses, an exact policy
passes its gate, the closed-loop search finds a defect no open-loop check sees, the counterexamples
round-trip as points, and bad budgets are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from harness.policies.exact import ClosedFormPolicy

from harness import verify
from harness.checks import resolve_checks
from harness.checks.falsify import POINTS_FILE, SearchSpace, falsify_horizon
from harness.cli import main
from harness.dataset import build_dataset, load_dataset, read_points
from harness.parallel import InlineExecutor
from harness.problems import get_problem
from harness.sampling import make_sampler
from tests.test_checks_policy import lq_arrays

#: the planted defect: +0.1 on u at the centre of a Gaussian bump in the (unit-scaled) x0 box; it is
#: >= +0.05 on a 4-ball of radius sqrt(2 ln 2) * WIDTH = 0.169, i.e. 0.40% of the box, so B = 100
#: uniform samples miss that region with probability 0.996^100 = 0.67. Outside, the policy is exact up
#: to the bump's tail (1e-4 at distance 0.5): a flat plateau would give no optimiser anything to follow.
PEAK, WIDTH, CENTRE, FOUND = 0.1, 0.1434, 0.75, 0.05


class Planted(ClosedFormPolicy):
    """The lq oracle plus the planted bump, in every column."""

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        u = super().controls(x0, ref)
        pb = self.problem
        z = (np.asarray(x0, dtype=float) - pb.x0_low) / (pb.x0_high - pb.x0_low)
        bump = PEAK * np.exp(-np.sum((z - CENTRE) ** 2, axis=-1) / (2 * WIDTH**2))
        return u + bump[:, None, None]


#: the planted closed-loop defect: exact wherever the dataset's initial states lie (the sampler's x0
#: box), off by AWAY x the unit-scaled distance outside it. Every open-loop check samples the box and
#: sees nothing; lq's closed loops from the box (8 steps, c = 3) leave it in about a fifth of the
#: states and the offset pushes them further out (measured on 400 sampled states: 21 % leave the box,
#: 10 % cost more than 1.05 x MPC's)
AWAY = 2.0
#: closed loops per arm, and the L_policy / L_mpc the search must find for the defect: with these
#: settings, the search's worst over seeds 0..19 was >= 70 (random sampling's as low as 1.02)
LOOPS, CLOSED_LOOP_FOUND = 24, 2.0


class ExactInTheBox(ClosedFormPolicy):
    """The lq oracle inside the sampler's x0 box, plus ``AWAY x`` the distance outside it."""

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        u = super().controls(x0, ref)
        low, high = make_sampler(self.problem, None, 1).x0_box
        z = (np.asarray(x0, dtype=float) - low) / (high - low)
        outside = np.maximum(np.maximum(-z, z - 1), 0).max(axis=-1)
        return u + AWAY * outside[:, None, None]


def closed_loop_falsify(policy, out):
    """``--checks falsify`` with the closed-loop search (c = 3, 8 steps), and 4 solves at N = 1 open loop."""
    report = verify(
        policy, checks="falsify", out=out, problem="lq", horizons=[1], cycles=[3], steps=8, seed=0,
        progress=False, thresholds={"falsify_budget": 4, "falsify_loops": LOOPS}, workers=1,
    )  # fmt: skip
    return report.sections["falsify"]


def test_not_in_all():
    assert "falsify" not in [c.name for c in resolve_checks("all")]
    assert [c.name for c in resolve_checks("falsify,bounds")] == ["falsify", "bounds"]


def test_search_space_decodes_the_sampler_domain(vehicle):
    sampler = make_sampler(vehicle, None, 15)
    space = SearchSpace.of(sampler, 0)
    assert space.dim == 4 + 4 and space.searches_reference
    x0, ref, params = space.decode(np.array([np.zeros(8), np.ones(8)]))
    assert np.allclose(x0, [vehicle.x0_low, vehicle.x0_high])
    t = np.arange(1, 16) * vehicle.dt
    top = params[1]
    expected = top["amplitude"] * np.sin(2 * np.pi * t / top["period"] + top["phase"]) + top["offset"]
    assert top["amplitude"] == 1.5 and np.allclose(ref[1, :, 0], expected)
    assert np.allclose(ref[0, :, 0], params[0]["offset"])  # amplitude 0: the offset alone
    uniform = SearchSpace.of(make_sampler(vehicle, {"reference": {"family": "uniform"}}, 15), 0)
    assert uniform.dim == 4 and not uniform.searches_reference
    _, refs, _ = uniform.decode(np.random.default_rng(0).uniform(size=(3, 4)))
    assert np.all(refs == refs[0])


@pytest.mark.slow
def test_planted_defect_found_by_search_missed_by_random(lq):
    """10 seeds x (100 searched + 100 sampled) exact ipopt solves at N = 3 with the default budget."""
    policy, sampler = Planted(lq), make_sampler(lq, None, lq.N_max)
    found = {"search": 0, "random": 0}
    for seed in range(10):
        row = falsify_horizon(
            policy, SearchSpace.of(sampler, seed), 3, 100, seed, "ipopt", {}, InlineExecutor()
        )
        for arm in found:
            assert row[arm]["solves"] == 100 and row[arm]["uncertified"] == 0
            found[arm] += row[arm]["worst_abs_error"] >= FOUND
    print(f"planted defect found in {found['search']}/10 seeds by the search, {found['random']}/10 by random")
    assert found["search"] >= 7 and found["random"] <= 5, found


def test_exact_policy_passes_the_gate_and_points_round_trip(lq, tmp_path):
    out = tmp_path / "report"
    report = verify(
        "closed-form", checks="falsify", out=out, problem="lq", horizons=[2, 5], seed=3, progress=False,
        thresholds={"falsify_budget": 16, "max_worst_error": 1e-6}, workers=1,
    )  # fmt: skip
    section = report.sections["falsify"]
    assert section.passed and report.passed
    rows = section.details["horizons"]
    assert [r["N"] for r in rows] == [2, 5]
    for row in rows:
        assert row["search"]["solves"] == row["random"]["solves"] == 16
        assert 0 <= row["search"]["worst_error"] < 1e-6 and row["random"]["worst_error"] < 1e-6
    assert (out / "falsify.png").stat().st_size > 0 and section.figures == ["falsify.png"]
    points = read_points(out / POINTS_FILE, lq, lq.N_max)
    # the worst of each arm per N, search first
    assert np.allclose(points.x0, [r[arm]["worst_x0"] for r in rows for arm in ("search", "random")])
    data = out / "data"
    build_dataset(data, "lq", horizons=[2, 5], points=out / POINTS_FILE, workers=1, progress=False)
    arrays = load_dataset(data)
    assert np.allclose(arrays.x0, points.x0) and all(arrays.success[n].all() for n in (2, 5))
    again = verify("closed-form", data, checks="policy_error", out=tmp_path / "again", progress=False)
    assert again.passed


def test_gate_fails_the_planted_defect(lq, tmp_path):
    """The normalised bump peak is 0.1 / (u_max - u_min) = 0.005; found at >= half of it, gated at 1e-3."""
    report = verify(
        Planted(lq), checks="falsify", out=tmp_path, problem="lq", horizons=[3], seed=0, progress=False,
        thresholds={"max_worst_error": 1e-3}, workers=1,
    )  # fmt: skip
    section = report.sections["falsify"]
    row = section.details["horizons"][0]
    assert not section.passed and not report.passed
    assert row["search"]["worst_abs_error"] >= FOUND and row["search"]["worst_error"] > 1e-3
    line = json.loads((tmp_path / POINTS_FILE).read_text().splitlines()[0])
    assert line["id"] == "falsify-N3" and line["error"] == pytest.approx(row["search"]["worst_error"])


def test_closed_loop_variant_finds_nothing_for_the_exact_policy(lq, tmp_path):
    """The good control: lq's oracle costs in closed loop what exact MPC (ipopt) costs."""
    closed = closed_loop_falsify("closed-form", tmp_path).details["closed_loop"]
    assert closed["c"] == 3 and closed["search"]["loops"] == closed["random"]["loops"] == LOOPS
    for arm in ("search", "random"):
        assert closed[arm]["worst_ratio"] == pytest.approx(1.0, abs=1e-5)
    x0 = read_points(tmp_path / POINTS_FILE, lq, 0, need_ref=False).x0
    assert np.allclose(x0[-1], closed["search"]["worst_x0"])


def test_closed_loop_variant_finds_a_defect_the_open_loop_checks_miss(lq, tmp_path):
    """Planted defect: :class:`ExactInTheBox` is exact at every sampled point (policy_error passes,
    the open-loop search finds nothing), yet the closed-loop search finds an initial state in the box
    whose closed loop costs more than CLOSED_LOOP_FOUND times MPC's."""
    policy = ExactInTheBox(lq)
    x0, ref = make_sampler(lq, None, 5).sample(1, range(500))
    assert np.array_equal(policy.controls(x0, ref), ClosedFormPolicy(lq).controls(x0, ref))
    opened = verify(policy, lq_arrays(lq, samples=40), ["policy_error"], tmp_path / "open", progress=False)
    assert opened.passed
    section = closed_loop_falsify(policy, tmp_path / "closed")
    (row,) = section.details["horizons"]
    assert row["search"]["worst_error"] < 1e-9 and row["random"]["worst_error"] < 1e-9
    closed = section.details["closed_loop"]
    assert closed["search"]["worst_ratio"] > CLOSED_LOOP_FOUND, closed["search"]
    low, high = make_sampler(lq, None, 1).x0_box
    worst = np.array(closed["search"]["worst_x0"])
    assert np.all((low <= worst) & (worst <= high))  # it starts where the policy is exact
    assert closed["search"]["L_policy"] > CLOSED_LOOP_FOUND * closed["search"]["L_mpc"] > 0
    line = json.loads((tmp_path / "closed" / POINTS_FILE).read_text().splitlines()[-1])
    assert line["id"] == "falsify-closed-loop-c3" and np.allclose(line["x0"], worst)


def test_seconds_budget_stops_the_search_and_random_matches_it(lq):
    """A time limit below one solve: one generation of the search, then as many random draws."""
    space = SearchSpace.of(make_sampler(lq, None, 5), 0)
    row = falsify_horizon(ClosedFormPolicy(lq), space, 2, 100, 0, "ipopt", {}, InlineExecutor(), seconds=1e-9)
    assert 2 <= row["search"]["solves"] < 100 and row["random"]["solves"] == row["search"]["solves"]


@pytest.mark.parametrize(
    "option, message",
    [
        (["--falsify-budget", "0"], "falsify_budget must be >= 2"),
        (["--falsify-budget", "x"], "not a valid integer"),
        (["--falsify-seconds", "-1"], "must be >= 0"),
        (["--falsify-loops", "1"], "falsify_loops must be 0"),
        (["--max-worst-error", "-1"], "must be >= 0"),
    ],
)
def test_bad_budgets_exit_2(tmp_path, option, message):
    args = ["verify", "--policy", "zero", "--problem", "lq", "--checks", "falsify", "--out", str(tmp_path)]
    result = CliRunner().invoke(main, [*args, *option])
    assert result.exit_code == 2 and message in result.output, result.output


def test_problem_without_reference_parameters_searches_x0_only():
    pb = get_problem("double_integrator")
    space = SearchSpace.of(make_sampler(pb, {"reference": {"family": "constant", "value": 1.0}}, 15), 0)
    assert space.dim == 2 and space.searches_reference and space.params == ()
