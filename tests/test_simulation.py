"""The one closed-loop simulator: its reference convention, the LQ closed form, MPC through it,
and the numpy and torch shrinking-horizon rollouts agreeing on the same policy."""

import copy

import numpy as np
import pytest
import torch
from harness.policies import load_policy
from harness.policies.rmpc import Arch, build_net
from harness.policies.training import rollout_cost
from harness.solvers import Solution, get_solver

from harness.ops import numpy_ops
from harness.sampling import make_sampler, parse_reference
from harness.simulation import (
    MPCController,
    PolicyController,
    closed_loop_cost,
    model_step,
    reference_values,
    reference_window,
    shift_warm,
    shrinking_horizon_rollout,
    simulate,
)

REFERENCE, _ = parse_reference("sine:amplitude=1,period=5")


class Spy:
    """Records every window it is shown; answers zero."""

    name, max_cycles = "spy", 100

    def __init__(self, problem):
        self.problem, self.seen = problem, []

    def controls(self, x0, ref):
        self.seen.append(ref.copy())
        return np.zeros((x0.shape[0], ref.shape[1], self.problem.n_u))


def test_window_is_the_references_of_the_next_states(lq):
    r = reference_values(REFERENCE, lq.dt, 10)
    assert np.allclose(r[:, 0], REFERENCE(np.arange(10) * lq.dt))
    assert np.array_equal(reference_window(r, 2, 3), r[3:6])  # at step k: r_{k+1..k+c}
    spy = Spy(lq)
    simulate(PolicyController(spy), model_step(lq), np.zeros((2, 4)), r, steps=3, horizon=4)
    for k, seen in enumerate(spy.seen):
        assert seen.shape == (2, 4, 1) and np.array_equal(seen[0, :, 0], r[k + 1 : k + 5, 0])


def lq_feedback(problem, x0, r, steps, c):
    """Controls and L of the LQ receding-horizon law u = K x + G r_{k+1..k+c}, driven by hand,
    its gains read off the closed form: the independent rendering of a closed loop."""
    a, b = problem.matrices
    k_gain = problem.optimal_controls(np.eye(4), np.zeros((4, c, 1)), c)[:, 0, 0]
    g_gain = problem.optimal_controls(np.zeros((c, 4)), np.eye(c)[..., None], c)[:, 0, 0]
    x, total, us = x0.copy(), np.zeros(len(x0)), []
    for k in range(steps):
        u = (x @ k_gain + g_gain @ r[k + 1 : k + 1 + c, 0])[:, None]
        us.append(u)
        x = x @ a.T + u @ b.T
        total += problem.utility(x, r[k + 1], u, numpy_ops)
    return np.stack(us, axis=1), total


def test_receding_loop_equals_the_lq_feedback_law(lq):
    c, steps = 5, 20
    x0 = make_sampler(lq).sample(3, range(4))[0]
    r = reference_values(REFERENCE, lq.dt, steps + c + 1)
    run = simulate(PolicyController(load_policy("closed-form", lq)), model_step(lq), x0, r, steps, c)
    u, total = lq_feedback(lq, x0, r, steps, c)
    np.testing.assert_allclose(run.u, u, atol=1e-12)
    np.testing.assert_allclose(closed_loop_cost(lq, run.x, run.u, r), total, rtol=1e-10)


def test_mpc_controller_matches_the_policy_loop_and_warm_starts_shifted(lq):
    c, steps = 4, 12
    x0 = make_sampler(lq).sample(5, range(1))[0]
    r = reference_values(REFERENCE, lq.dt, steps + c + 1)
    exact = simulate(PolicyController(load_policy("closed-form", lq)), model_step(lq), x0, r, steps, c)
    mpc = MPCController(get_solver("ipopt", lq))
    run = simulate(mpc, model_step(lq), x0, r, steps, c)
    assert mpc.failures == 0 and np.allclose(run.u, exact.u, atol=1e-7)
    first = mpc.solutions[0]
    assert np.array_equal(shift_warm(first).u, np.concatenate([first.u[1:], first.u[-1:]]))
    one = Solution(np.ones((1, 1)), np.zeros((2, 4)), 0.0, "ok", True, 1, 0.0)
    assert np.array_equal(shift_warm(one).u, one.u)  # N = 1: the previous control again


def test_shrinking_rollout_uses_the_remaining_references(lq):
    x0, ref = make_sampler(lq, n_ref=6).sample(1, range(3))
    spy = Spy(lq)
    shrinking_horizon_rollout(spy, x0, ref, 4)
    assert [seen.shape[1] for seen in spy.seen] == [4, 3, 2, 1]
    for i, seen in enumerate(spy.seen, start=1):
        assert np.array_equal(seen, ref[:, i - 1 : 4])


class Float64Policy:
    """An RMPC network evaluated in float64, so both rollouts see the same map."""

    def __init__(self, net, problem, n):
        self.net, self.problem, self.max_cycles, self.name = net, problem, n, "rmpc64"

    def controls(self, x0, ref):
        with torch.no_grad():
            return self.net(torch.tensor(x0), torch.tensor(ref)).numpy()


@pytest.mark.parametrize("name", ["lq", "vehicle"])
def test_numpy_and_torch_rollouts_agree(name, lq, vehicle):
    problem = {"lq": lq, "vehicle": vehicle}[name]
    torch.manual_seed(0)
    net = copy.deepcopy(build_net(problem, Arch(hidden=16, head=(16,), activation="relu"))).double()
    n = 8
    x0, ref = make_sampler(problem, n_ref=n).sample(2, range(32))
    u = shrinking_horizon_rollout(Float64Policy(net, problem, n), x0, ref, n)
    numpy_cost = problem.cost(x0, u, ref)
    with torch.no_grad():
        torch_cost = rollout_cost(net, problem, torch.tensor(x0), torch.tensor(ref), None).numpy()
    assert np.all(np.abs(u) > 0)  # a real rollout, not a zero policy
    np.testing.assert_allclose(torch_cost, numpy_cost, rtol=1e-9)
