"""e_N, the policy's Bellman consistency and the bounds monitor, on lq where the optimum is exact."""

from pathlib import Path

import numpy as np
import pytest
from harness.policies import load_policy
from harness.policies.base import check_inputs

from harness import verify
from harness.checks.bounds import bounds_section
from harness.checks.monitor import BoundsMonitor
from harness.dataset import DatasetArrays
from harness.sampling import make_sampler
from harness.simulation import shrinking_horizon_rollout

HORIZONS = list(range(1, 9))


def run_check(name, policy, data, out, thresholds=None, horizons=HORIZONS):
    """One check through the verification API; its report.json section."""
    report = verify(policy, data, [name], out, thresholds, horizons=horizons)
    return report.as_dict()["checks"][name]


def check_policy_error(policy, data, horizons, out, max_error=0.02, from_horizon=5):
    limits = {"max_error": max_error, "error_from_horizon": from_horizon}
    return run_check("policy_error", policy, data, out, limits, horizons)


def check_bellman_policy(policy, data, horizons, out, max_cost_gap=0.05):
    return run_check("bellman", policy, data, out, {"max_cost_gap": max_cost_gap}, horizons)


def check_bounds(monitor):
    return bounds_section(monitor).as_dict()


def lq_arrays(problem, samples=12, horizons=HORIZONS, seed=3) -> DatasetArrays:
    """A dataset of lq's closed-form optima (no solver needed), shaped like ``load_dataset``'s."""
    x0, ref = make_sampler(problem, n_ref=max(horizons)).sample(seed, range(samples))
    u = {n: problem.optimal_controls(x0, ref, n) for n in horizons}
    return DatasetArrays(
        path=Path("memory"),
        manifest={},
        problem=problem,
        solver="closed-form",
        sample_id=np.arange(samples),
        x0=x0,
        ref=ref,
        horizons=list(horizons),
        u=u,
        x={n: problem.rollout(x0, u[n]) for n in horizons},
        cost={n: problem.cost(x0, u[n], ref[:, :n]) for n in horizons},
        success={n: np.ones(samples, bool) for n in horizons},
    )


class Offset:
    """The exact policy plus a constant: e_N must be exactly offset / span."""

    def __init__(self, problem, offset):
        self.inner, self.offset = load_policy("closed-form", problem), offset
        self.name, self.problem, self.max_cycles = "offset", problem, 100

    def controls(self, x0, ref):
        return self.inner.controls(x0, ref) + self.offset


class FixedHorizon:
    """Answers every cycle count with its own horizon's optimum (refs padded with the last one)."""

    def __init__(self, problem, horizon):
        self.problem, self.horizon, self.name, self.max_cycles = problem, horizon, "fixed", 100

    def controls(self, x0, ref):
        x0, ref = check_inputs(self, x0, ref)
        pad = np.concatenate([ref, np.repeat(ref[:, -1:], self.horizon, axis=1)], axis=1)
        u0 = self.problem.optimal_controls(x0, pad, self.horizon)[:, :1]
        return np.repeat(u0, ref.shape[1], axis=1)


class Broken:
    def __init__(self, problem, value):
        self.problem, self.value, self.name, self.max_cycles = problem, value, "broken", 100

    def controls(self, x0, ref):
        return np.full((x0.shape[0], ref.shape[1], 1), self.value)


@pytest.fixture(scope="module")
def data(lq):
    return lq_arrays(lq)


def test_exact_policy_scores_zero_error(lq, data, tmp_path):
    section = check_policy_error(load_policy("closed-form", lq), data, HORIZONS, tmp_path)
    assert section["passed"]
    assert [r["N"] for r in section["horizons"]] == HORIZONS
    assert max(r["e"] for r in section["horizons"]) < 1e-12
    assert (tmp_path / section["figures"][0]).is_file()


def test_error_is_the_papers_definition(lq, data, tmp_path):
    stacked = np.concatenate([data.u[n][:, 0, 0] for n in HORIZONS])
    span = stacked.max() - stacked.min()
    section = check_policy_error(Offset(lq, 0.01 * span), data, HORIZONS, tmp_path, max_error=0.02)
    for row in section["horizons"]:
        assert row["e"] == pytest.approx(0.01, rel=1e-9)
        assert row["abs_error_max"] == pytest.approx(0.01 * span, rel=1e-9)
    assert section["passed"]
    assert not check_policy_error(Offset(lq, 0.03 * span), data, HORIZONS, tmp_path)["passed"]


def test_threshold_only_gates_from_horizon(lq, data, tmp_path):
    section = check_policy_error(load_policy("zero", lq), data, HORIZONS, tmp_path, from_horizon=5)
    rows = {r["N"]: r for r in section["horizons"]}
    assert not section["passed"]
    assert rows[1]["threshold"] is None and rows[1]["passed"]
    assert rows[5]["threshold"] == 0.02 and not rows[5]["passed"]


def test_failed_solves_are_excluded_and_counted(lq, tmp_path):
    data = lq_arrays(lq)
    data.u[3][:2] = np.nan
    data.success[3][:2] = False
    row = check_policy_error(load_policy("closed-form", lq), data, HORIZONS, tmp_path)["horizons"][2]
    assert row["samples"] == 10 and row["excluded_failed_solves"] == 2 and row["passed"]


def test_nonfinite_policy_outputs_fail(lq, data, tmp_path):
    section = check_policy_error(Broken(lq, np.nan), data, HORIZONS, tmp_path)
    assert not section["passed"]
    assert all(r["nonfinite_policy_outputs"] == 12 for r in section["horizons"])


def test_exact_rollout_reproduces_the_optimal_sequence(lq, data):
    for n in (1, 4, 8):
        u = shrinking_horizon_rollout(load_policy("closed-form", lq), data.x0, data.ref, n)
        assert np.max(np.abs(u - data.u[n])) < 1e-12


def test_bellman_exact_policy_is_consistent(lq, data, tmp_path):
    section = check_bellman_policy(load_policy("closed-form", lq), data, HORIZONS, tmp_path)
    assert section["passed"]
    for row in section["horizons"]:
        assert abs(row["cost_gap_mean"]) < 1e-12 and row["sequence_error_max"] < 1e-12
    assert all((tmp_path / f).is_file() for f in section["figures"])


def test_bellman_catches_a_fixed_horizon_policy(lq, data, tmp_path):
    fixed = FixedHorizon(lq, 8)
    e = check_policy_error(fixed, data, HORIZONS, tmp_path)["horizons"][-1]
    assert e["e"] < 1e-12  # exact at its own horizon, from x0 ...
    section = check_bellman_policy(fixed, data, HORIZONS, tmp_path, max_cost_gap=1e-6)
    gap = {r["N"]: r for r in section["horizons"]}
    assert gap[8]["cost_gap_mean"] > 1e-6 and gap[8]["sequence_error_max"] > 1e-4  # ... but not along it
    assert not section["passed"]


def test_bellman_zero_policy_fails(lq, data, tmp_path):
    section = check_bellman_policy(load_policy("zero", lq), data, HORIZONS, tmp_path)
    assert not section["passed"]
    assert section["horizons"][-1]["cost_gap_mean"] > 0.05


def test_bounds_monitor_counts_every_violation(lq, data):
    ok = BoundsMonitor(load_policy("closed-form", lq))
    ok.controls(data.x0, data.ref)
    assert check_bounds(ok)["passed"] and ok.controls_checked == 12 * 8
    for value, worst in ((10.5, 0.5), (-11.0, 1.0), (np.inf, np.inf), (-np.inf, np.inf)):
        bad = BoundsMonitor(Broken(lq, value))
        bad.controls(data.x0, data.ref[:, :2])
        section = check_bounds(bad)
        assert not section["passed"] and section["violations"] == 24
        assert section["worst_excess"] == pytest.approx(worst)


def test_bounds_count_nan_as_missing_not_as_a_value(lq, data):
    monitor = BoundsMonitor(Broken(lq, np.nan))
    monitor.controls(data.x0, data.ref[:, :2])
    assert monitor.missing == 24 and monitor.violations == 0 and monitor.controls_checked == 0
    assert not check_bounds(monitor)["passed"]  # nothing was checked: no evidence
    monitor.policy = load_policy("closed-form", lq)
    monitor.controls(data.x0, data.ref[:, :2])
    assert check_bounds(monitor)["passed"] and check_bounds(monitor)["missing"] == 24


def test_bounds_tolerance_and_nothing_seen(lq, data):
    edge = BoundsMonitor(Broken(lq, 10.0 + 1e-12))
    edge.controls(data.x0, data.ref[:, :1])
    assert check_bounds(edge)["passed"]
    assert not check_bounds(BoundsMonitor(Broken(lq, 0.0)))["passed"]  # no controls checked: no evidence
