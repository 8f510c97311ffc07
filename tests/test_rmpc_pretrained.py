"""The shipped vehicle policy: e_N < 2% for every N in 1..15 on freshly solved held-out points."""

from pathlib import Path

import pytest

from harness.dataset import build_dataset, load_dataset
from harness.metrics import policy_error
from policies import load_policy

PRETRAINED = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "vehicle-rmpc.pt"


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("heldout") / "vehicle"
    build_dataset(out, "vehicle", horizons=range(1, 16), samples=60, seed=2026, workers=1, progress=False)
    return load_dataset(out)


def test_pretrained_vehicle_policy_is_within_2_percent_for_every_horizon(held_out):
    policy = load_policy(f"rmpc:{PRETRAINED}", held_out.problem)
    assert policy.max_cycles == 15
    e = policy_error(held_out.u0(), policy.controls(held_out.x0, held_out.ref[:, :15]))
    assert sorted(e) == list(range(1, 16))
    assert max(e.values()) < 0.02, {n: f"{v:.2%}" for n, v in e.items()}


def test_pretrained_checkpoint_records_how_it_was_made():
    from policies.checkpoint import load_checkpoint

    config = load_checkpoint(PRETRAINED, "rmpc").config
    training = config["training"]
    assert (training["objective"], training["lr"], training["iteration"]) == ("balanced", 1e-3, 6000)
    assert config["arch"] == {"hidden": 64, "head": [64, 64], "activation": "relu"}
    assert config["problem"]["name"] == "vehicle" and training["seed"] == 0
