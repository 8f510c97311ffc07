"""The RMPC network: bounded outputs for any input, the anytime property, input checks."""

import numpy as np
import pytest
import torch
from harness.policies.base import PolicyError
from harness.policies.rmpc import PRESETS, Arch, RMPCPolicy, build_net, parse_arch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tests.conftest import sample_points

TINY = Arch(hidden=8, head=(8, 8), activation="relu")


@pytest.fixture(scope="module")
def policy(vehicle):
    torch.manual_seed(3)
    return RMPCPolicy(build_net(vehicle, TINY), vehicle, max_cycles=15)


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False, width=32)


@settings(max_examples=40, deadline=None)
@given(
    x0=arrays(np.float64, (3, 4), elements=finite),
    ref=arrays(np.float64, (3, 6, 1), elements=finite),
)
def test_controls_stay_within_bounds_for_any_finite_input(policy, x0, ref):
    u = policy.controls(x0, ref)
    assert u.shape == (3, 6, 1)
    assert np.all(np.isfinite(u))
    assert np.all(np.abs(u) <= policy.problem.u_max + 1e-12)


def test_anytime_column_c_equals_a_c_cycle_call(policy, vehicle):
    x0, ref = sample_points(vehicle, 16, horizon=15, seed=4)
    full = policy.controls(x0, ref)
    for c in (1, 2, 7, 15):
        np.testing.assert_array_equal(policy.controls(x0, ref[:, :c]), full[:, :c])


def test_columns_differ_and_depend_on_later_references(policy, vehicle):
    """Not a constant map: column c sees r_c, and only columns >= c do."""
    x0, ref = sample_points(vehicle, 4, horizon=5, seed=5)
    changed = ref.copy()
    changed[:, 2] += 1.0
    a, b = policy.controls(x0, ref), policy.controls(x0, changed)
    np.testing.assert_array_equal(a[:, :2], b[:, :2])
    assert np.all(np.abs(a[:, 2:] - b[:, 2:]) > 0)


def test_inputs_are_normalised_by_the_sampling_box(vehicle):
    net = build_net(vehicle, TINY)
    high = torch.tensor(vehicle.x0_high, dtype=torch.float32)
    assert torch.allclose(net.x_norm(high), torch.ones(4))
    assert torch.allclose(net.r_norm(torch.tensor([vehicle.ref_low])), -torch.ones(1))


@pytest.mark.parametrize(
    "bad_x0, bad_ref, match",
    [
        ([[np.nan, 0, 0, 0]], np.zeros((1, 3, 1)), "finite"),
        ([[0, 0, 0, 0]], np.full((1, 3, 1), np.inf), "finite"),
        ([[0, 0, 0]], np.zeros((1, 3, 1)), "shape"),
        ([[0, 0, 0, 0]], np.zeros((1, 16, 1)), "1..15 cycles"),
        ([[0, 0, 0, 0]], np.zeros((1, 0, 1)), "1..15 cycles"),
    ],
)
def test_bad_inputs_raise_policy_error(policy, bad_x0, bad_ref, match):
    with pytest.raises(PolicyError, match=match):
        policy.controls(np.asarray(bad_x0, dtype=float), bad_ref)


def test_architectures_parse_and_bad_ones_are_refused():
    assert parse_arch("paper") == Arch(128, (128, 128, 128, 128), "relu") == PRESETS["paper"]
    assert parse_arch("gru=32,head=16x3,act=tanh") == Arch(32, (16, 16, 16), "tanh")
    assert parse_arch("gru=32,head=64/16") == Arch(32, (64, 16), "relu")
    for bad in ("gru=abc", "depth=3", "act=softsign", "gru=0"):
        with pytest.raises(PolicyError, match="architecture"):
            parse_arch(bad)


def test_saturated_float32_controls_stay_within_the_float64_bound(vehicle):
    """float32(0.2) = 0.2000000030 > 0.2: every learned backend must still return <= u_max."""
    from harness.policies.native import NativeRMPC

    torch.manual_seed(0)
    net = build_net(vehicle, parse_arch("gru=8,head=8x2,act=relu"))
    with torch.no_grad():
        net.head[-1].bias.fill_(50.0)  # saturate tanh: the output is u_max in float32
    policy = RMPCPolicy(net, vehicle, 5)
    x0, ref = np.zeros((3, 4)), np.zeros((3, 5, 1))
    with torch.no_grad():
        raw = net(torch.zeros(3, 4), torch.zeros(3, 5, 1)).double().numpy()
    assert raw.max() > 0.2  # the rounding this test is about
    for backend in (policy, NativeRMPC(policy)):
        u = backend.controls(x0, ref)
        assert u.max() <= 0.2 and u.max() == pytest.approx(0.2, abs=3e-8)  # float32: 1.5e-8 per ulp
