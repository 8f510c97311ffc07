"""The CasADi step as a torch operation agrees with the torch dynamics, in states and gradients."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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


def test_the_jit_leaves_the_working_directory_clean(tmp_path):
    """CasADi's shell compiler writes its C source and library to the working directory unless told
    otherwise; the bridge's go to a folder of its own, removed when the process exits."""
    code = (
        "import sys, torch; from harness.policies.bridge import BridgedProblem, jit_options;"
        "from harness.ops import torch_ops; from harness.problems import get_problem;"
        "pb = get_problem('cstr'); x = torch.zeros(2, pb.n_x, dtype=torch.float64);"
        "u = torch.zeros(2, pb.n_u, dtype=torch.float64); BridgedProblem(pb, 2).step(x, u, torch_ops());"
        "folder = jit_options()['jit_options']['directory']; import os;"
        "files = os.listdir(folder or '.'); assert any(f.endswith('.so') for f in files), files;"
        "print(folder or '.')"
    )
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    folder = Path(run.stdout.split()[-1])
    assert list(tmp_path.iterdir()) == [] and not folder.exists()
    assert "WARNING" not in run.stderr
