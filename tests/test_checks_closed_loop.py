"""Closed-loop cost L: the lq policy equals the analytic receding-horizon loop and exact MPC."""

import numpy as np
import pytest

from harness.checks.closed_loop import check_closed_loop, check_plants, reference_values, simulate_policy
from harness.ops import numpy_ops
from harness.parallel import executor
from harness.plants import parse_plant
from harness.sampling import make_sampler, parse_reference
from policies import load_policy

STEPS, CYCLES = 30, [1, 4, 8]
REFERENCE, _ = parse_reference("sine:amplitude=1,period=5")


@pytest.fixture(scope="module")
def x0(lq):
    return make_sampler(lq).sample(7, range(3))[0]


def analytic_cost(problem, x0, steps, c):
    """L of the LQ receding-horizon law u = K x + G r_{k+1..k+c}, its gains read off the closed form."""
    a, b = problem.matrices
    k_gain = problem.optimal_controls(np.eye(4), np.zeros((4, c, 1)), c)[:, 0, 0]
    g_gain = problem.optimal_controls(np.zeros((c, 4)), np.eye(c)[..., None], c)[:, 0, 0]
    r = REFERENCE(np.arange(steps + c + 1) * problem.dt)
    x, total = x0.copy(), np.zeros(len(x0))
    for k in range(steps):
        u = (x @ k_gain + g_gain @ r[k + 1 : k + 1 + c])[:, None]
        x = x @ a.T + u @ b.T
        total += problem.utility(x, r[k + 1 : k + 2], u, numpy_ops)
    return total


def test_reference_convention(lq):
    r = reference_values(REFERENCE, lq.dt, 5)
    assert r.shape == (5, 1) and np.allclose(r[:, 0], REFERENCE(np.arange(5) * lq.dt))
    seen = []

    class Spy:
        name, problem, max_cycles = "spy", lq, 100

        def controls(self, x0, ref):
            seen.append(ref[0, :, 0].copy())
            return np.zeros((x0.shape[0], ref.shape[1], 1))

    simulate_policy(Spy(), parse_plant("model", lq), np.zeros((2, 4)), r, steps=2, cycles=3)
    assert np.array_equal(seen[0], r[1:4, 0]) and np.array_equal(seen[1], r[2:5, 0])  # r_{k+1..k+c}


def test_closed_form_loop_equals_the_analytic_one_and_mpc(lq, x0, tmp_path):
    section = check_closed_loop(
        load_policy("closed-form", lq), x0, REFERENCE, STEPS, CYCLES, tmp_path, progress=False
    )
    assert section["passed"]
    for row in section["cycles"]:
        exact = analytic_cost(lq, x0, STEPS, row["c"]).mean()
        assert row["L_policy_mean"] == pytest.approx(exact, rel=1e-10)
        assert row["L_mpc_mean"] == pytest.approx(exact, rel=1e-7)
        assert row["mpc_failed_solves"] == 0
    saved = np.load(tmp_path / section["trajectories"])
    assert saved["x_policy"].shape == (3, 3, STEPS + 1, 4) and saved["u_mpc"].shape == (3, 3, STEPS, 1)
    assert all((tmp_path / f).is_file() for f in section["figures"])


def test_zero_policy_fails_the_closed_loop(lq, x0, tmp_path):
    section = check_closed_loop(
        load_policy("zero", lq), x0, REFERENCE, STEPS, [2, 8], tmp_path, progress=False
    )
    rows = {r["c"]: r for r in section["cycles"]}
    assert not section["passed"]
    assert rows[2]["passed"] and rows[2]["threshold"] is None  # c < 7 is reported, not gated
    assert not rows[8]["passed"] and rows[8]["ratio"] > 1.05


def test_mismatched_plant_moves_both_controllers_the_same_way(lq, x0, tmp_path):
    common = dict(x0=x0, reference=REFERENCE, steps=STEPS, cycles=[8], out_dir=tmp_path, progress=False)
    nominal = check_closed_loop(load_policy("closed-form", lq), **common)["cycles"][0]
    with executor(workers=2) as pool:  # the process-pool path gives the same numbers
        section = check_plants(load_policy("closed-form", lq), ["lq:mass=1650,mu=0.8"], pool=pool, **common)
    plant = section["plants"]["lq:mass=1650,mu=0.8"]["cycles"][0]
    assert section["passed"]
    assert plant["L_policy_mean"] == pytest.approx(plant["L_mpc_mean"], rel=1e-7)
    assert abs(plant["L_policy_mean"] / nominal["L_policy_mean"] - 1) > 1e-3
