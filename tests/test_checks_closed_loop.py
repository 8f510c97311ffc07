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
