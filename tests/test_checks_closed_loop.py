"""The closed-loop and plant checks: the lq policy equals the analytic receding-horizon loop and exact MPC."""

import numpy as np
import pytest

from harness import verify
from harness.sampling import parse_reference
from harness.simulation import reference_values
from tests.test_simulation import lq_feedback

STEPS, CYCLES = 30, [1, 4, 8]
REFERENCE, _ = parse_reference("sine:amplitude=1,period=5")


def closed_loop(policy, out, cycles=CYCLES, check="closed_loop", workers=1, **settings):
    """The closed-loop (or plant) check through the API, from 3 sampled lq states."""
    report = verify(
        policy, None, [check], out, problem="lq", cycles=cycles, steps=STEPS, initial_states=3, seed=7,
        workers=workers, progress=False, **settings,
    )  # fmt: skip
    return report.as_dict()["checks"][check]


def test_closed_form_loop_equals_the_analytic_one_and_mpc(lq, tmp_path):
    section = closed_loop("closed-form", tmp_path)
    x0 = np.array(section["initial_states"])
    assert section["passed"]
    for row in section["cycles"]:
        r = reference_values(REFERENCE, lq.dt, STEPS + row["c"] + 1)
        exact = lq_feedback(lq, x0, r, STEPS, row["c"])[1].mean()
        assert row["L_policy_mean"] == pytest.approx(exact, rel=1e-10)
        assert row["L_mpc_mean"] == pytest.approx(exact, rel=1e-7)
        assert row["mpc_failed_solves"] == 0
    saved = np.load(tmp_path / section["trajectories"])
    assert saved["x_policy"].shape == (3, 3, STEPS + 1, 4) and saved["u_mpc"].shape == (3, 3, STEPS, 1)
    assert all((tmp_path / f).is_file() for f in section["figures"])


def test_zero_policy_fails_the_closed_loop(lq, tmp_path):
    section = closed_loop("zero", tmp_path, cycles=[2, 8])
    rows = {r["c"]: r for r in section["cycles"]}
    assert not section["passed"]
    assert rows[2]["passed"] and rows[2]["threshold"] is None  # c < 7 is reported, not gated
    assert not rows[8]["passed"] and rows[8]["ratio"] > 1.05


def test_mismatched_plant_moves_both_controllers_the_same_way(lq, tmp_path):
    nominal = closed_loop("closed-form", tmp_path, cycles=[8])["cycles"][0]
    section = closed_loop(  # the process-pool path gives the same numbers
        "closed-form", tmp_path, [8], "plant", workers=2, plants=("lq:mass=1650,mu=0.8",)
    )
    plant = section["plants"]["lq:mass=1650,mu=0.8"]["cycles"][0]
    assert section["passed"]
    assert plant["L_policy_mean"] == pytest.approx(plant["L_mpc_mean"], rel=1e-7)
    assert abs(plant["L_policy_mean"] / nominal["L_policy_mean"] - 1) > 1e-3


class LongerHorizon:
    """The lq optimum over 15 steps whatever c is (the window's last reference held beyond it): far
    cheaper in closed loop than exact MPC at N = c, so it does not approximate that MPC."""

    def __init__(self, problem, horizon=15):
        self.problem, self.horizon, self.name, self.max_cycles = problem, horizon, "longer-horizon", 10**6

    def controls(self, x0, ref):
        held = np.repeat(ref[:, -1:], self.horizon, axis=1)
        window = np.concatenate([ref, held], axis=1)[:, : max(self.horizon, ref.shape[1])]
        u = self.problem.optimal_controls(x0, window, window.shape[1])[:, 0]
        return np.repeat(u[:, None], ref.shape[1], axis=1)


def test_the_gate_is_two_sided_unless_worse_only_is_asked(lq, tmp_path):
    """A policy 28% cheaper than MPC at c = 8 fails the default gate and passes worse-only; a costlier
    one (zero) fails both; the direction is in report.json's thresholds and in the description."""
    cheaper = LongerHorizon(lq)
    report = verify(
        cheaper, None, ["closed_loop"], tmp_path / "two", problem="lq", cycles=[8], steps=STEPS,
        initial_states=3, seed=7, progress=False,
    ).as_dict()  # fmt: skip
    (row,) = report["checks"]["closed_loop"]["cycles"]
    assert row["ratio"] < 0.95 and not row["passed"] and not report["passed"]
    assert report["thresholds"]["cost_gate"] == "two-sided"
    assert report["checks"]["closed_loop"]["cost_gate"] == "two-sided"
    assert "cost_gate two-sided" in report["checks"]["closed_loop"]["description"]
    worse_only = {"cost_gate": "worse-only"}
    section = closed_loop(cheaper, tmp_path / "worse", cycles=[8], thresholds=worse_only)
    assert section["passed"] and section["cycles"][0]["ratio"] == pytest.approx(row["ratio"])
    assert "cost_gate worse-only" in section["description"]
    zero = closed_loop("zero", tmp_path / "zero", cycles=[8], thresholds=worse_only)
    assert not zero["passed"] and zero["cycles"][0]["ratio"] > 1.05


def test_an_unknown_gate_direction_is_refused(tmp_path):
    from harness.checks import VerifyError

    with pytest.raises(VerifyError, match="cost_gate must be one of two-sided, worse-only, got 'both'"):
        closed_loop("zero", tmp_path, thresholds={"cost_gate": "both"})


def test_within_gate_directions():
    from harness.checks.closed_loop import within_gate

    assert within_gate(-0.5, 0.05, "worse-only") and not within_gate(-0.5, 0.05, "two-sided")
    assert not within_gate(0.06, 0.05, "worse-only") and not within_gate(0.06, 0.05, "two-sided")
    assert within_gate(0.05, 0.05, "two-sided") and within_gate(-0.05, 0.05, "two-sided")
    nan = float("nan")
    assert not within_gate(nan, 0.05, "two-sided") and not within_gate(nan, 0.05, "worse-only")


def test_cost_figures_are_redrawn_from_report_json_alone(lq, tmp_path):
    from harness.checks.closed_loop import redraw_cost_figures

    section = closed_loop("closed-form", tmp_path, cycles=[2, 8])
    (tmp_path / section["trajectories"]).unlink()  # the npz is not committed: not needed
    (tmp_path / "closed_loop_cost.png").unlink()
    assert redraw_cost_figures(tmp_path) == [tmp_path / "closed_loop_cost.png"]
    assert (tmp_path / "closed_loop_cost.png").stat().st_size > 0
