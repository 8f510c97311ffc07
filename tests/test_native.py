"""The native RMPC kernel: it reproduces the torch policy, and refuses to run when it would not."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from harness.policies import native
from harness.policies.anytime import AnytimeController, RecurrentStepper, TorchStepper, recurrent_stepper
from harness.policies.base import PolicyError
from harness.policies.native import NativeError, NativeRMPC
from harness.policies.rmpc import RMPCPolicy, build_net, parse_arch

CYCLES = 6


@pytest.fixture(scope="module", autouse=True)
def kernel_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RMPC_NATIVE_CACHE", str(tmp_path_factory.mktemp("native-cache")))
        yield


def tiny_policy(problem, arch="gru=8,head=8x2,act=relu", seed=0) -> RMPCPolicy:
    torch.manual_seed(seed)
    return RMPCPolicy(build_net(problem, parse_arch(arch)), problem, CYCLES)


def points(problem, n, seed=1):
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(problem.x0_low * 1.5, problem.x0_high * 1.5, size=(n, problem.n_x))
    return x0, rng.uniform(-2.5, 2.5, size=(n, CYCLES, problem.n_r))


@pytest.mark.parametrize("act", ["relu", "tanh", "elu"])
def test_kernel_reproduces_torch(vehicle, act):
    policy = tiny_policy(vehicle, f"gru=12,head=10/7,act={act}")
    fast = NativeRMPC(policy)
    x0, ref = points(vehicle, 50)
    np.testing.assert_allclose(fast.controls(x0, ref), policy.controls(x0, ref), atol=1e-5)


def test_fast_path_is_the_last_column(vehicle):
    policy = tiny_policy(vehicle)
    fast = NativeRMPC(policy)
    x0, ref = points(vehicle, 5)
    want = policy.controls(x0, ref)
    for b in range(5):
        for c in range(1, CYCLES + 1):
            np.testing.assert_allclose(fast.control(x0[b], ref[b, :c]), want[b, c - 1], atol=1e-5)


def test_stepper_gives_every_column(vehicle):
    policy = tiny_policy(vehicle)
    x0, ref = points(vehicle, 1)
    want = policy.controls(x0, ref)[0]
    for stepper in (NativeRMPC(policy), TorchStepper(policy)):
        assert isinstance(stepper, RecurrentStepper)
        stepper.start(x0[0])
        for c in range(CYCLES):
            stepper.cycle(ref[0, c])
            np.testing.assert_allclose(stepper.output(), want[c], atol=1e-5)


def test_anytime_with_real_clock_applies_a_policy_column(vehicle):
    policy = tiny_policy(vehicle)
    x0, ref = points(vehicle, 1)
    ctrl = AnytimeController(recurrent_stepper(policy))
    u, rec = ctrl.control(x0[0], ref[0], budget_s=1.0)
    assert rec.cycles == CYCLES
    np.testing.assert_allclose(u, policy.controls(x0, ref)[0, -1], atol=1e-5)


def test_non_finite_inputs_are_refused(vehicle):
    fast = NativeRMPC(tiny_policy(vehicle))
    x0, ref = points(vehicle, 1)
    bad = x0[0].copy()
    bad[2] = np.nan
    with pytest.raises(PolicyError, match="finite"):
        fast.control(bad, ref[0])
    ref_bad = ref[0].copy()
    ref_bad[3] = np.inf
    with pytest.raises(PolicyError, match="finite"):
        fast.control(x0[0], ref_bad)
    with pytest.raises(PolicyError, match="finite"):
        fast.controls(bad[None], ref)
    with pytest.raises(PolicyError, match="cycles"):
        fast.control(x0[0], np.zeros((CYCLES + 1, 1)))


def test_a_kernel_that_disagrees_is_refused(vehicle, monkeypatch):
    real = native.pack_parameters
    monkeypatch.setattr(native, "pack_parameters", lambda net, u_max: real(net, u_max) * np.float32(1.01))
    with pytest.raises(NativeError, match="disagrees"):
        NativeRMPC(tiny_policy(vehicle))


def test_missing_compiler_is_a_native_error(vehicle, monkeypatch, tmp_path):
    monkeypatch.setenv("RMPC_NATIVE_CACHE", str(tmp_path))  # nothing cached
    with pytest.raises(NativeError, match="compiler"):
        NativeRMPC(tiny_policy(vehicle, seed=3), compiler="no-such-cc")
    # ... and the anytime controller falls back to torch when asked for "auto"
    monkeypatch.setenv("CC", "no-such-cc")
    assert isinstance(recurrent_stepper(tiny_policy(vehicle, seed=3)), TorchStepper)


def test_stepper_needs_a_recurrent_policy(vehicle):
    from harness.policies.exact import ZeroPolicy

    with pytest.raises(PolicyError, match="recurrent"):
        recurrent_stepper(ZeroPolicy(vehicle))


def test_loading_the_kernel_keeps_ieee_subnormals(vehicle):
    """A -ffast-math link would turn on flush-to-zero for the whole process (numpy, CasADi too)."""
    smallest_normal = np.float64(np.finfo(np.float64).tiny)
    NativeRMPC(tiny_policy(vehicle, seed=3)).controls(*points(vehicle, 2))
    assert smallest_normal / 2 > 0
