"""The CasADi step as a torch operation agrees with the torch dynamics, in states and gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from harness.policies.bridge import BridgedProblem
from harness.policies.rmpc import Arch
from harness.policies.training import Trainer, TrainSettings, auto_dynamics

from harness.ops import torch_ops
from harness.problems import get_problem

PROBLEMS = ("vehicle", "double_integrator", "cartpole", "cstr", "chain", "quadrotor")


def batch(pb, rows, dtype=torch.float64, seed=0):
    rng = np.random.default_rng(seed)
    x = torch.tensor(rng.uniform(pb.x0_low, pb.x0_high, (rows, pb.n_x)), dtype=dtype, requires_grad=True)
    u = torch.tensor(rng.uniform(pb.u_min, pb.u_max, (rows, pb.n_u)), dtype=dtype, requires_grad=True)
    return x, u


@pytest.mark.parametrize("name", PROBLEMS)
def test_the_bridge_gives_the_torch_step_and_its_gradients(name):
    pb = get_problem(name)
    bridged = BridgedProblem(pb, 16)
    x, u = batch(pb, 11)  # fewer rows than the mapped size: padded, as a balanced rollout's prefix
    w = torch.randn(11, pb.n_x, dtype=torch.float64)
    grads = []
    for problem in (pb, bridged):
        y = problem.step(x, u, torch_ops())
        (gx, gu) = torch.autograd.grad((y * w).sum(), (x, u))
        grads.append((y.detach(), gx, gu))
    for ours, theirs in zip(grads[1], grads[0], strict=True):
        np.testing.assert_allclose(ours.numpy(), theirs.numpy(), rtol=1e-9, atol=1e-9)


def test_the_bridge_gradient_matches_finite_differences():
    pb = get_problem("cstr")
    bridged = BridgedProblem(pb, 4)
    x, u = batch(pb, 4)
    w = torch.randn(4, pb.n_x, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda a, b: (bridged.step(a, b, torch_ops()) * w).sum(), (x, u), eps=1e-6, atol=1e-5, rtol=1e-4
    )


def test_training_through_the_bridge_has_the_torch_loss():
    """The continuous-time problems train through the bridge by default; its loss is torch's."""
    assert (
        auto_dynamics(get_problem("cstr")) == "casadi"
        and auto_dynamics(get_problem("double_integrator")) == "torch"
    )
    kw = dict(
        problem={"name": "cstr"}, arch=Arch(8, (8,)), horizons=(4,), batch=8, seed=3, objective="balanced"
    )
    bridged, plain = Trainer(TrainSettings(**kw)), Trainer(TrainSettings(**kw, dynamics="torch"))
    assert bridged.settings.dynamics == "casadi" and isinstance(bridged.dynamics, BridgedProblem)
    assert bridged.checkpoint().config["training"]["dynamics"] == "casadi"
    x0, ref, starts = bridged.rollout_batch()
    losses = [float(t.loss(x0, ref, starts).detach()) for t in (bridged, plain)]
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)
