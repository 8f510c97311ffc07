"""The safety layer: a planted constraint-breaking policy is made safe, and the scheme's parts hold."""

from __future__ import annotations

import numpy as np
import pytest
from harness.policies import load_policy
from harness.policies.base import PolicyError
from harness.policies.safety import SafetyLayer

from harness.dataset import build_dataset
from harness.ops import numpy_ops
from harness.problems import get_problem
from harness.simulation import model_step, policy_controller, simulate
from harness.verification import verify

FULL_THROTTLE = "tests.policies_for_tests:full_throttle"
DI = get_problem("double_integrator")


def closed_loop(spec, x0, steps=40, window=15):
    policy = load_policy(spec, DI)
    r = np.full((steps + window + 1, 1), 3.0)
    run = simulate(policy_controller(policy), model_step(DI), x0, r, steps, window)
    return policy, run, DI.constraints(run.x[:, 1:], run.u, numpy_ops)


def test_the_layer_makes_a_planted_constraint_breaking_policy_safe_in_closed_loop():
    x0 = np.array([[0.0, 0.0], [2.0, 0.5], [-2.0, -0.9], [0.0, 1.0]])
    _, bare, h_bare = closed_loop(FULL_THROTTLE, x0)
    assert h_bare.max() > 1.0  # the planted defect: |v| <= 1 broken by far
    safe, run, h = closed_loop(f"safe:{FULL_THROTTLE}", x0)
    assert h.max() <= 1e-9, h.max()
    assert np.all(run.u >= DI.u_min - 1e-12) and np.all(run.u <= DI.u_max + 1e-12)
    counts = safe.counts
    assert counts.unsafe == 0 and counts.fallback > 0
    assert counts.candidate + counts.fallback + counts.backup == x0.shape[0] * 40
    # where the candidate is safe, the policy's own control is applied: from rest, five steps of
    # full throttle end at v = 0.5; fifteen would end at 1.5, so there the brake starts instead
    _, short, _ = closed_loop(f"safe:{FULL_THROTTLE}", x0[:1], steps=1, window=5)
    assert short.u[0, 0, 0] == DI.u_max[0] and run.u[0, 0, 0] == 0.0


def test_a_safe_candidate_passes_through_unchanged():
    """A policy that never breaks a constraint is not touched (the layer is not just a brake)."""
    x0 = np.array([[0.0, 0.0], [1.0, -0.3]])
    _, bare, _ = closed_loop("zero", x0)
    safe, run, _ = closed_loop("safe:zero", x0)
    assert np.array_equal(run.u, bare.u) and safe.counts.candidate == 2 * 40


def test_candidates_shrink_the_horizon_along_the_prediction():
    layer = SafetyLayer(load_policy(FULL_THROTTLE, DI))
    x0, ref = np.array([[0.0, 0.5]]), np.full((1, 6, 1), 3.0)
    u, x = layer.candidate(x0, ref)
    assert u.shape == (1, 6, 1) and x.shape == (1, 7, 2)
    assert np.allclose(x[0, :, 1], 0.5 + 0.1 * np.arange(7))
    assert not layer.safe(u, x)[0]  # v reaches 1.1 at step 6
    assert layer.safe(u[:, :5], x[:, :6])[0]


def test_the_fallback_is_the_shifted_safe_sequence_extended_by_the_backup():
    layer = SafetyLayer(load_policy("zero", DI))
    u = np.array([[[0.3], [-0.2], [0.1]]])
    x = DI.rollout(np.array([[0.0, 0.9]]), u)
    su, sx = layer.shift(u, x, 3)
    assert np.array_equal(su[0, :2], u[0, 1:])
    assert su[0, 2, 0] == pytest.approx(DI.backup(x[:, -1], numpy_ops)[0, 0])
    assert np.allclose(sx, DI.rollout(x[:, 1], su))


def test_the_backup_keeps_the_terminal_set_invariant():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-3, 3, 2000), rng.uniform(-1, 1, 2000)])
    for _ in range(30):
        u = DI.backup(x, numpy_ops)
        assert np.all(np.abs(u) <= DI.u_max)
        x_next = DI.step(x, u, numpy_ops)
        assert np.all(DI.constraints(x_next, u, numpy_ops) <= 1e-12)
        assert np.all(DI.terminal_set(x_next, numpy_ops) <= 1e-12)
        assert np.all(np.abs(x_next[:, 1]) <= np.abs(x[:, 1]) + 1e-15)
        x = x_next


def test_open_loop_queries_replace_unsafe_columns_by_the_backup():
    layer = SafetyLayer(load_policy(FULL_THROTTLE, DI))
    x0, ref = np.array([[0.0, 0.95], [0.0, -0.5]]), np.full((2, 4, 1), 3.0)
    u = layer.controls(x0, ref)
    brake = DI.backup(x0[:1], numpy_ops)[0, 0]
    assert np.allclose(u[0, :, 0], brake)  # v = 0.95: every candidate breaks v <= 1
    assert np.allclose(u[1, :, 0], 1.0)  # v = -0.5: four steps of throttle stay below 1


def test_verify_passes_the_constraints_check_with_the_layer_and_fails_without(tmp_path):
    data = tmp_path / "di"
    build_dataset(data, "double_integrator", horizons=range(1, 6), samples=4, workers=1, progress=False)
    settings = {"cycles": [5], "steps": 20, "initial_states": 3, "workers": 1}
    bare = verify(FULL_THROTTLE, data, ["constraints"], tmp_path / "bare", progress=False, **settings)
    layer = load_policy(f"safe:{FULL_THROTTLE}", DI)
    safe = verify(layer, data, ["constraints"], tmp_path / "safe", progress=False, **settings)
    assert not bare.sections["constraints"].passed
    assert safe.sections["constraints"].passed
    # the closed loops ran the layer's own controller, with its fallback memory (not its memoryless
    # open-loop answers): its counts saw every closed-loop step, fallbacks among them
    counts = layer.counts
    assert counts.candidate + counts.fallback + counts.backup >= 3 * 20 and counts.fallback > 0


def test_a_layer_needs_a_policy_and_is_not_stacked():
    with pytest.raises(PolicyError, match="needs a policy"):
        load_policy("safe", DI)
    with pytest.raises(PolicyError, match="already has a safety layer"):
        load_policy(f"safe:safe:{FULL_THROTTLE}", DI)


def test_the_filter_keeps_a_constraint_breaking_policy_on_its_own_candidates():
    """filter:SPEC projects each breaking control instead of dropping the candidate: full throttle
    rides v = 1 - margin (a = (1 - margin - v) / dt at the last step before it), never falls back,
    and keeps every constraint."""
    from harness.policies.safety import FILTER_MARGIN

    x0 = np.array([[0.0, 0.0], [2.0, 0.5], [-2.0, -0.9], [0.0, 0.95]])
    filtered, run, h = closed_loop(f"filter:{FULL_THROTTLE}", x0)
    assert h.max() <= 0 and filtered.counts.fallback == 0 and filtered.counts.unsafe == 0
    assert filtered.counts.candidate == x0.shape[0] * 40 and filtered.counts.projected > 0
    assert run.u[3, 0, 0] == pytest.approx((1 - FILTER_MARGIN - 0.95) / DI.dt)
    assert np.allclose(run.x[:, 25:, 1], 1 - FILTER_MARGIN, atol=1e-12)  # riding the limit, not braking
    _, hose, _ = closed_loop(f"safe:{FULL_THROTTLE}", x0)
    assert not np.allclose(hose.x[:, 25:, 1], 1 - FILTER_MARGIN, atol=1e-3)  # the plain layer brakes instead


def test_the_filter_leaves_a_safe_policy_alone():
    x0 = np.array([[0.0, 0.0], [1.0, -0.3]])
    _, bare, _ = closed_loop("zero", x0)
    filtered, run, _ = closed_loop("filter:zero", x0)
    assert np.array_equal(run.u, bare.u) and filtered.counts.projected == 0


def test_the_projection_is_the_smallest_change_that_keeps_a_nonlinear_constraint():
    """On the CSTR (eight state bounds through RK4 substeps, two controls) random controls that break
    a bound are projected inside every bound, and no control on a fine grid that keeps them is
    closer (in units of the control ranges) by more than the grid's step."""
    from harness.policies.safety import Projection

    from harness.sampling import make_sampler

    pb = get_problem("cstr")
    x, _ = make_sampler(pb, n_ref=1).sample(0, range(200))
    u = np.random.default_rng(0).uniform(pb.u_min, pb.u_max, size=(200, pb.n_u))
    h = pb.constraints(pb.step(x, u, numpy_ops), u, numpy_ops)
    breaking = np.flatnonzero(np.any(h > 0, axis=-1))
    assert len(breaking) >= 10  # the planted defect: these controls break a bound
    projected, count = Projection(pb)(x, u)
    assert count == len(breaking)
    keep = np.setdiff1d(np.arange(200), breaking)
    assert np.array_equal(projected[keep], u[keep])
    h_after = pb.constraints(pb.step(x, projected, numpy_ops), projected, numpy_ops)
    assert h_after.max() <= 0
    span = pb.u_max - pb.u_min
    grid = np.stack(
        np.meshgrid(*(np.linspace(lo, hi, 201) for lo, hi in zip(pb.u_min, pb.u_max, strict=True))), -1
    )
    grid = grid.reshape(-1, pb.n_u)
    for k in breaking[:5]:
        xs = np.repeat(x[k : k + 1], len(grid), axis=0)
        ok = np.all(pb.constraints(pb.step(xs, grid, numpy_ops), grid, numpy_ops) <= 0, axis=-1)
        best = np.min(np.linalg.norm((grid[ok] - u[k]) / span, axis=-1))
        mine = np.linalg.norm((projected[k] - u[k]) / span)
        assert mine <= best + np.sqrt(pb.n_u) / 200, (k, mine, best)
