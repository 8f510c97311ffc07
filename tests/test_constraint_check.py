"""The constraints check: path constraints of the policy and of exact MPC, open and closed loop."""

import numpy as np
import pytest

import harness.checks.closed_loop as closed_loop_module
from harness import verify
from harness.checks import VerifyError
from harness.checks.constraints import NO_CONSTRAINTS, tally
from harness.dataset import build_dataset, load_dataset
from harness.stats import Guarantee, clopper_pearson_upper

FULL_THROTTLE = "tests.policies_for_tests:full_throttle"
HORIZONS, CYCLES, STEPS, STATES = range(1, 7), [2, 6], 20, 3
POLICY_ROWS = ("open loop", "closed loop")


@pytest.fixture(scope="module")
def di_data(tmp_path_factory):
    """A small double-integrator dataset: setpoints far enough away to drive v onto |v| <= 1."""
    out = tmp_path_factory.mktemp("data") / "di"
    build_dataset(out, "double_integrator", horizons=HORIZONS, samples=5, workers=1, progress=False)
    return out


@pytest.fixture
def mpc_calls(monkeypatch):
    """The cycle counts each exact-MPC closed-loop batch was solved for, in this test."""
    calls, real = [], closed_loop_module.mpc_runs

    def counted(*args, **kwargs):
        calls.append(list(args[5]))
        return real(*args, **kwargs)

    monkeypatch.setattr(closed_loop_module, "mpc_runs", counted)
    return calls


def run(policy, data, out, checks=("constraints",), **settings):
    settings = {"cycles": CYCLES, "steps": STEPS, "initial_states": STATES, "workers": 1, **settings}
    return verify(policy, data, list(checks), out, progress=False, **settings)


def rows_by_mode(section):
    return {(row["mode"], row["controller"].startswith("MPC")): row for row in section.summary}


def throttle_violations(v0, steps, tol=1e-6, dt=0.1):
    """Closed form for u = u_max = 1: v_i = v0 + i dt, so v_i <= 1 fails exactly when v0 + i dt > 1 + tol."""
    i = np.arange(1, steps + 1)
    return int(np.sum(np.asarray(v0)[:, None] + dt * i > 1.0 + tol))


def test_full_throttle_fails_exact_mpc_beside_it_passes(di_data, tmp_path, mpc_calls):
    report = run(FULL_THROTTLE, di_data, tmp_path, checks=("closed_loop", "constraints"))
    section = report.sections["constraints"]
    rows = rows_by_mode(section)
    assert not section.passed and not report.passed
    for mode in POLICY_ROWS:
        policy, mpc = rows[mode, False], rows[mode, True]
        assert policy["passed"] is False and policy["step_share"] > 0
        assert policy["trajectory_ucb95"] >= policy["trajectory_share"] > 0
        assert policy["max h[v <= v_max]"] > 0.1
        assert mpc["violating_steps"] == 0 and mpc["passed"] is None  # shown beside, not gated
        assert max(v for k, v in mpc.items() if k.startswith("max h")) <= 1e-6
    # the counts are the closed form's, not merely positive
    d = section.details
    v0 = np.array(report.sections["closed_loop"].details["initial_states"])[:, 1]
    assert d["closed_loop"]["policy"]["steps"] == len(CYCLES) * STATES * STEPS
    assert d["closed_loop"]["policy"]["violating_steps"] == len(CYCLES) * throttle_violations(v0, STEPS)
    x0 = load_dataset(di_data).x0
    assert d["open_loop"]["policy"]["violating_steps"] == sum(
        throttle_violations(x0[:, 1], n) for n in HORIZONS
    )
    assert d["open_loop"]["policy"]["steps"] == len(x0) * sum(HORIZONS)
    # exact MPC was solved once per c (by closed_loop) and reused here
    assert sorted(c for call in mpc_calls for c in call) == CYCLES
    assert d["closed_loop"]["mpc_source"] == {"reused from an earlier check": CYCLES}
    assert section.figures == ["constraints_closed_loop.png"] and (tmp_path / section.figures[0]).is_file()
    assert "## constraints: FAIL" in (tmp_path / "report.md").read_text()


def test_exact_mpc_policy_passes_on_the_active_limit(di_data, tmp_path, mpc_calls):
    report = run("solver:ipopt", di_data, tmp_path, cycles=[4], steps=15, initial_states=2)
    section = report.sections["constraints"]
    assert section.passed and report.passed
    assert all(row["violating_steps"] == 0 and row["steps"] > 0 for row in section.summary)
    assert [row["passed"] for row in section.summary] == [True, None, True, None]
    # zero violations is not for want of trying: the optimum rides |v| = 1 in both modes
    for mode in POLICY_ROWS:
        mpc = rows_by_mode(section)[mode, True]
        assert max(v for k, v in mpc.items() if k.startswith("max h")) > -1e-6
    assert mpc_calls == [[4]]  # no closed_loop in this run: the check solved MPC itself
    assert section.details["closed_loop"]["mpc_source"] == {"solved": [4]}


def test_tally_counts_tolerance_and_nonfinite_steps():
    h = np.array([[1e-6, -1.0], [2e-6, -1.0], [np.nan, -1.0], [-0.5, -0.2]])
    t = tally(h, ("a", "b"), 1e-6)  # one step per initial state
    assert (t["steps"], t["violating_steps"], t["nonfinite"]) == (4, 2, 1)  # h = tol is within tolerance
    assert t["step_share"] == 0.5 and t["trajectory_ucb95"] == clopper_pearson_upper(2, 4)
    assert t["max_h"] == {"a": 2e-6, "b": -0.2}  # over the finite steps
    assert t["guarantee"] is None and t["trajectory_upper"] == clopper_pearson_upper(2, 4, 0.95)


def test_tally_bound_at_guarantee_delta_and_the_guarantee_use_the_constraint_tolerance():
    h = np.array([[0.5e-6], [2e-6]] + [[-1.0]] * 98)  # one violation beyond tol = 1e-6 in 100 states
    t = tally(h, ("a",), 1e-6, delta=0.1, guarantee=Guarantee(eps=1.0, mu=0.05, delta=0.05))
    assert t["confidence"] == 0.9 and t["trajectory_upper"] == clopper_pearson_upper(1, 100, 0.9)
    g = t["guarantee"]
    assert (g["eps"], g["n"], g["k"]) == (1e-6, 100, 1)  # the guarantee's own eps = 1 would count 0
    assert g["certified"] == (clopper_pearson_upper(1, 100, 0.95) <= 0.05)


def test_bad_gates_are_refused_before_anything_runs(di_data, tmp_path):
    with pytest.raises(VerifyError, match="max_violation_share must be in"):
        run(FULL_THROTTLE, di_data, tmp_path, thresholds={"max_violation_share": 2})
    with pytest.raises(VerifyError, match="constraint_tol must be >= 0"):
        run(FULL_THROTTLE, di_data, tmp_path, thresholds={"constraint_tol": -1})


def test_problem_without_path_constraints_passes_with_the_summary(tmp_path, monkeypatch):
    data = tmp_path / "lq"
    build_dataset(data, "lq", horizons=range(1, 3), samples=3, workers=1, progress=False)
    monkeypatch.setattr(closed_loop_module, "mpc_runs", None)  # nothing may be solved
    report = run("zero", data, tmp_path / "r")
    section = report.sections["constraints"]
    assert report.passed and section.summary == [{"constraints": NO_CONSTRAINTS, "passed": True}]
    assert section.figures == [] and "no path constraints" in section.description
    assert "no path constraints" in (tmp_path / "r" / "report.md").read_text()
