"""What the package ships is addressable by name: pretrained policies and sampler files."""

import numpy as np
import pytest
from harness.policies import PolicyError, load_policy
from harness.policies.loaders import PRETRAINED, shipped

from harness.problems import get_problem
from harness.sampling import SAMPLERS, make_sampler, shipped_samplers


def test_a_shipped_policy_by_name_is_the_shipped_file():
    by_name = load_policy("rmpc:pretrained/vehicle")
    by_path = load_policy(f"rmpc:{PRETRAINED / 'vehicle-rmpc.pt'}")
    x0, ref = make_sampler(by_name.problem, n_ref=15).sample(0, range(4))
    assert np.array_equal(by_name.controls(x0, ref), by_path.controls(x0, ref))
    assert "pretrained/vehicle" in shipped("rmpc")


def test_an_unknown_shipped_name_is_a_one_line_error_listing_what_is_shipped():
    with pytest.raises(
        PolicyError, match=r"no shipped rmpc policy 'pretrained/boat' \(shipped: .*pretrained/vehicle"
    ):
        load_policy("rmpc:pretrained/boat")


def test_every_policy_the_suite_shipped_loads_for_its_problem():
    """``harness suite publish``'s checkpoints load by name, for the problem its manifest names."""
    import json

    from harness.policies.loaders import PRETRAINED

    manifest = json.loads((PRETRAINED / "suite-policies.json").read_text())
    assert manifest
    for name, entry in manifest.items():
        policy = load_policy(f"rmpc:pretrained/{name}")
        assert policy.problem.spec == load_policy(f"rmpc:pretrained/{name}", entry["problem"]).problem.spec
        assert (PRETRAINED / f"{name}-rmpc.jsonl").exists() and entry["command"].startswith("harness train")


def test_a_users_own_file_of_that_path_wins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pretrained").mkdir()
    (tmp_path / "pretrained" / "vehicle").write_bytes(b"not a checkpoint")
    with pytest.raises(PolicyError, match="pretrained/vehicle"):
        load_policy("rmpc:pretrained/vehicle")  # the local file was read, not the shipped one


def test_a_shipped_sampler_by_name_is_its_file_and_every_problem_default_is_shipped():
    vehicle = get_problem("vehicle")
    by_name = make_sampler(vehicle, "vehicle-lane-change", n_ref=20).sample(0, range(5))
    by_path = make_sampler(vehicle, SAMPLERS / "vehicle-lane-change.toml", n_ref=20).sample(0, range(5))
    assert all(np.array_equal(a, b) for a, b in zip(by_name, by_path, strict=True))
    from harness.problems import BUILTIN

    for name in BUILTIN:
        declared = get_problem(name).sampler_file
        assert declared is None or declared.removesuffix(".toml") in shipped_samplers()
