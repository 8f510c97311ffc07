"""End-to-end verify of the shipped pretrained RMPC policy: small sizes pass, and the state that
makes the committed full-size report (``reports/verify-pretrained``) fail fails here too."""

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.dataset import build_dataset

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "policies" / "pretrained" / "vehicle-rmpc.pt"
FULL_REPORT = ROOT / "reports" / "verify-pretrained" / "report.json"
#: the mismatched plant, initial state (0-based, of --seed 1) and cycle counts where the full run's
#: policy loses to MPC: this state alone is over 90% of its 50-state mean L at c = 13 (checked below)
LOST_PLANT, LOST_STATE, LOST_CYCLES = "vehicle:mass=1650,mu=0.8", 47, (13, 14, 15)


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    """Exact ipopt optima at points the training never drew (seed 5 of the dataset sampler)."""
    out = tmp_path_factory.mktemp("data") / "vehicle"
    build_dataset(out, "vehicle", horizons=range(1, 16), samples=20, seed=5, workers=1, progress=False)
    return out


@pytest.mark.slow
def test_pretrained_rmpc_passes_every_check_at_small_sizes(held_out, tmp_path):
    """Every default check passes on 20 held-out samples and closed loops from 3 initial states
    (c = 7 and 15, 60 steps). It shows the checks run end to end and the policy is sound at these
    sizes, not that it passes at full size: the committed full run fails ``plant`` (next test)."""
    args = [
        "-q",
        "verify",
        "--policy",
        f"rmpc:{PRETRAINED}",
        "--dataset",
        str(held_out),
        "--out",
        str(tmp_path),
    ]
    small = ["--cycles", "7,15", "--initial-states", "3", "--steps", "60", "--workers", "1"]
    result = CliRunner().invoke(main, args + small)
    report = json.loads((tmp_path / "report.json").read_text())
    checks = report["checks"]
    assert list(checks) == ["policy_error", "bellman", "closed_loop", "plant", "constraints", "bounds"]
    assert checks["bounds"]["violations"] == 0 and checks["bounds"]["missing"] == 0
    worst_gap = max(h["cost_gap_mean"] for h in checks["bellman"]["horizons"])
    assert worst_gap < 0.05, "the recurrent policy's shrinking-horizon rollout is near-optimal"
    failing = {name: s["summary"] for name, s in checks.items() if not s["passed"]}
    assert result.exit_code == 0 and report["passed"], failing


def _full_run() -> tuple[dict, dict]:
    """The committed full run's options and its plant section for :data:`LOST_PLANT`."""
    report = json.loads(FULL_REPORT.read_text())
    return report["options"], report["checks"]["plant"]["plants"][LOST_PLANT]


@pytest.mark.slow
def test_pretrained_rmpc_fails_the_plant_check_from_the_state_the_full_report_fails_on(tmp_path):
    """From initial state 47 of the full run (read from its report.json), on the heavier,
    lower-friction plant, the policy's L is far above exact MPC's at c = 13..15, as the committed
    report says: the plant check fails, with the policy worse (not better) than MPC."""
    options, full = _full_run()
    committed = {row["c"]: row for row in full["cycles"]}
    assert all(not committed[c]["passed"] and committed[c]["ratio"] > 1 for c in LOST_CYCLES)
    x0 = full["initial_states"][LOST_STATE]
    (tmp_path / "x0.jsonl").write_text(json.dumps({"x0": x0}) + "\n")
    args = ["-q", "verify", "--policy", f"rmpc:{PRETRAINED}", "--checks", "plant", "--plant", LOST_PLANT]
    args += ["--initial-states-file", str(tmp_path / "x0.jsonl"), "--steps", str(options["steps"])]
    args += ["--reference", options["reference"], "--mpc-solver", options["mpc_solver"]]
    args += ["--cycles", ",".join(map(str, LOST_CYCLES)), "--workers", "1", "--out", str(tmp_path / "r")]
    result = CliRunner().invoke(main, args)
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert result.exit_code == 1 and not report["passed"], result.output
    rows = {row["c"]: row for row in report["checks"]["plant"]["plants"][LOST_PLANT]["cycles"]}
    threshold = full["max_cost_ratio"]
    for c in LOST_CYCLES:
        assert not rows[c]["passed"] and rows[c]["ratio"] - 1 > threshold, (c, rows[c])
    # this one state is most of the full run's mean policy cost at c = 13 (50 states)
    assert rows[13]["L_policy_mean"] > 0.9 * len(full["initial_states"]) * committed[13]["L_policy_mean"]
