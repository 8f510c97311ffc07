"""The anytime check end to end on a tiny policy (structure, figures, bad profiles)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from harness.policies.rmpc import RMPCPolicy, build_net, parse_arch

from harness.checks.anytime import PASS_SHARE, AnytimeError, anytime_section, budget_profile, plot_cycles
from harness.sampling import parse_reference


@pytest.fixture(scope="module")
def tiny(vehicle):
    torch.manual_seed(0)
    return RMPCPolicy(build_net(vehicle, parse_arch("gru=8,head=8x1")), vehicle, 6)


def test_profiles(tmp_path):
    assert np.all(budget_profile("constant", 0.2, 5) == 0.2e-3)
    r = budget_profile("random:low=0.01,high=0.1,seed=3", 0.2, 500)
    assert (
        0.01e-3 <= r.min()
        and r.max() <= 0.1e-3
        and np.all(r == budget_profile("random:seed=3,low=0.01,high=0.1", 1, 500))
    )
    trace = tmp_path / "budgets.txt"
    trace.write_text("0.1\n0.2\n0.3\n")
    assert budget_profile(f"trace:{trace}", 0.2, 7).tolist() == pytest.approx([1e-4, 2e-4, 3e-4] * 2 + [1e-4])


@pytest.mark.parametrize(
    "spec, message",
    [
        ("steady", "unknown budget profile"),
        ("random:low=0.3,high=0.1", "low <= high"),
        ("random:width=3", "random:low"),
        ("trace:/no/such/file", "cannot read"),
    ],
)
def test_bad_profiles(spec, message):
    with pytest.raises(AnytimeError, match=message):
        budget_profile(spec, 0.2, 10)


def test_bad_trace_contents(tmp_path):
    trace = tmp_path / "t.txt"
    trace.write_text("0.1\nfast\n")
    with pytest.raises(AnytimeError, match="one number"):
        budget_profile(f"trace:{trace}", 0.2, 10)
    trace.write_text("0.1\n-1\n")
    with pytest.raises(AnytimeError, match="positive"):
        budget_profile(f"trace:{trace}", 0.2, 10)


def test_check_section(tiny, vehicle, tmp_path):
    reference, _ = parse_reference("sine:amplitude=1,period=5")
    x0 = np.array([[0.5, 0.02, -0.1, 0.05], [0.1, 0.0, 0.0, 0.0]])
    result = anytime_section(
        tiny, vehicle, x0, reference, 25, 0.05, ["constant", "random"], max_initial_states=2
    )
    section = {
        **result.as_dict(),
        "figures": [plot_cycles(tmp_path / "cycles.png", result.details["profiles"])],
    }
    assert [row["profile"] for row in section["summary"]] == ["constant", "random"]
    assert (tmp_path / section["figures"][0]).stat().st_size > 1000
    json.dumps(section, allow_nan=False)  # what report.json will hold (no NaN, no cycle)
    verdicts = ("overrun <= cycle+output", "overrun <= 1 cycle", "k >= fixed c")
    assert section["passed"] is all(row[v] for row in section["summary"] for v in verdicts)
    for row, res in zip(section["summary"], section["profiles"].values(), strict=True):
        runs = [run["anytime"] for run in res["initial_states"]]
        assert len(runs) == 2 and runs[0] == res["anytime"]
        for a, f, m in ((run["anytime"], run["fixed"], run["mpc"]) for run in res["initial_states"]):
            assert len(a["k"]) == 25 and all(1 <= k <= 6 for k in a["k"])
            assert 1 <= f["c"] <= 6 and m["N"] == 6
            assert m["timeouts"] <= m["not_converged"] <= 25
            assert np.isfinite([a["L"], f["L"], m["L"]]).all()
            # the controller's exact guarantee holds on the real clock too, whatever the machine's load
            assert a["over_cycle_and_output"] == 0
        # each verdict is its count, summed over both initial states, against the 99% share
        unforced = 2 * 25 - sum(a["forced"] for a in runs)
        over = sum(a["over_one_cycle"] for a in runs)
        reached = sum(a["steps_k_at_least_fixed"] for a in runs)
        assert row["steps over cycle+output"] == f"0/{unforced}" and row["overrun <= cycle+output"] is True
        assert row["steps over 1 cycle"] == f"{over}/{unforced}"
        assert row["overrun <= 1 cycle"] is (over <= (1 - PASS_SHARE) * unforced)
        assert row["steps k >= fixed c"] == f"{reached}/50"
        assert row["k >= fixed c"] is (reached >= PASS_SHARE * 50)


def test_bad_budget_refused(tiny, vehicle, tmp_path):
    reference, _ = parse_reference("sine")
    with pytest.raises(AnytimeError, match="budget"):
        anytime_section(tiny, vehicle, np.zeros(4), reference, 5, 0.0, None)
    with pytest.raises(AnytimeError, match="unknown budget profile"):
        anytime_section(tiny, vehicle, np.zeros(4), reference, 5, 0.2, ["nope"])
