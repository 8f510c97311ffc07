"""Column-selective policies: exact MPC as a policy solves only the horizons a caller uses."""

import numpy as np
import pytest
from harness.policies import load_policy
from harness.policies.base import PolicyError

from harness.checks.monitor import BoundsMonitor
from harness.problems import get_problem
from harness.simulation import PolicyController, model_step, simulate


@pytest.fixture(scope="module")
def policy():
    return load_policy("solver:ipopt", get_problem("double_integrator"))


class Counting:
    """Counts the horizons a solver is asked to solve."""

    def __init__(self, solver):
        self.solver, self.horizons = solver, []

    def solve(self, x0, ref, horizon, warm=None):
        self.horizons.append(horizon)
        return self.solver.solve(x0, ref, horizon, warm)


def test_asked_columns_equal_the_full_answer_and_the_rest_are_nan(policy):
    x0, ref = np.array([[1.0, 0.5], [-2.0, -0.9]]), np.full((2, 6, 1), 0.5)
    full = policy.controls(x0, ref)
    some = policy.controls(x0, ref, cycles=[2, 6])
    assert np.array_equal(some[:, [1, 5]], full[:, [1, 5]])
    assert np.isnan(np.delete(some, [1, 5], axis=1)).all()
    with pytest.raises(PolicyError, match="cycles must be in 1..6"):
        policy.controls(x0, ref, cycles=[7])


def test_the_closed_loop_solves_one_horizon_per_state_and_step(policy, monkeypatch):
    counting = Counting(policy.solver)
    monkeypatch.setattr(policy, "solver", counting)
    monitor = BoundsMonitor(policy)
    x0 = np.array([[1.0, 0.0], [0.0, 0.5]])
    r = np.zeros((12, 1))  # one time-indexed reference for both states
    run = simulate(PolicyController(monitor), model_step(policy.problem), x0, r, 4, 5)
    assert counting.horizons == [5] * (4 * 2)  # before: 1..5 at every state and step
    assert np.isfinite(run.u).all()
    assert monitor.controls_checked == 4 * 2 and monitor.missing == 0  # unasked columns are not missing
