"""End-to-end verify of the shipped pretrained RMPC policy (small sizes; the full report is in reports/)."""

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from harness.cli import main
from harness.dataset import build_dataset

PRETRAINED = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "vehicle-rmpc.pt"


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    """Exact ipopt optima at points the training never drew (seed 5 of the dataset sampler)."""
    out = tmp_path_factory.mktemp("data") / "vehicle"
    build_dataset(out, "vehicle", horizons=range(1, 16), samples=20, seed=5, workers=1, progress=False)
    return out


@pytest.mark.slow
def test_pretrained_rmpc_passes_every_check(held_out, tmp_path):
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
