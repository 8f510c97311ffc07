"""The native kernels of the mlp and stepmlp baselines reproduce their torch networks."""

from __future__ import annotations

import numpy as np
import pytest
from harness.policies.native import NativeError
from harness.policies.native_mlp import NativeMLP
from harness.policies.rmpc import Arch
from harness.policies.training import Trainer, TrainSettings


def trained(kind, horizons, problem="cstr", activation="relu"):
    """A briefly trained policy (not the initial weights: every layer has moved)."""
    s = TrainSettings(
        problem={"name": problem}, kind=kind, arch=Arch(16, (16, 16), activation), horizons=horizons,
        objective="paper", lr=1e-2, batch=16, seed=4,
    )  # fmt: skip
    trainer = Trainer(s)
    for _ in range(3):
        trainer.step()
    return trainer.policy()


@pytest.mark.parametrize(
    "kind, horizons, activation",
    [("stepmlp", (6,), "relu"), ("mlp", (1, 3, 6), "tanh"), ("mlp", (2,), "elu")],
)
def test_the_kernel_gives_the_torch_controls(kind, horizons, activation):
    policy = trained(kind, horizons, activation=activation)
    native = NativeMLP(policy)  # checks itself on 16 points first
    pb = policy.problem
    rng = np.random.default_rng(1)
    x0 = rng.uniform(pb.x0_low, pb.x0_high, (20, pb.n_x))
    ref = rng.uniform(pb.ref_low, pb.ref_high, (20, policy.max_cycles, pb.n_r))
    theirs = policy.controls(x0, ref)
    for c in native.horizons:
        ours = np.stack([native.control(x0[b], ref[b, :c]) for b in range(20)])
        scale = np.maximum(1, (pb.u_max - pb.u_min) / 2)
        assert np.max(np.abs(ours - theirs[:, c - 1]) / scale) <= 1e-5
        assert np.all(ours >= pb.u_min) and np.all(ours <= pb.u_max)  # CSTR's box is asymmetric


def test_a_kernel_that_disagrees_is_refused():
    """A planted defect: one weight of the compiled network's buffer changed."""
    native = NativeMLP(trained("stepmlp", (4,), problem="double_integrator"))
    native.kernels[1].params[40] += 0.5  # a weight of the first layer (after the normalisers)
    with pytest.raises(NativeError, match="disagrees"):
        native._agree(16)


def test_a_kernel_refuses_non_finite_inputs_and_unknown_horizons():
    from harness.policies.base import PolicyError

    native = NativeMLP(trained("mlp", (2, 4), problem="double_integrator"))
    with pytest.raises(PolicyError, match="finite"):
        native.control(np.array([np.nan, 0.0]), np.zeros((2, 1)))
    with pytest.raises(PolicyError, match="answers for"):
        native.control(np.zeros(2), np.zeros((3, 1)))
