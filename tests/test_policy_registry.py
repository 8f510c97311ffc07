"""Policy specs: every backend by name, and bad checkpoints refused with a typed error."""

import json
import sys
import types
from importlib.metadata import EntryPoint

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from harness.policies import available_policies, load_policy
from harness.policies.base import Policy, PolicyError
from harness.policies.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from harness.policies.mlp import MLPPolicy
from harness.policies.rmpc import Arch, RMPCPolicy
from harness.policies.training import Trainer, TrainSettings

import harness
from harness.cli import main
from tests.conftest import sample_points

TINY = Arch(hidden=6, head=(6,), activation="relu")


@pytest.fixture(scope="module")
def trainers():
    """An lq RMPC trainer and an mlp bank for horizons 2 and 4, two iterations each."""
    rmpc = Trainer(TrainSettings(problem={"name": "lq"}, arch=TINY, horizons=(4,), batch=8))
    rmpc.run(2, quiet=True)
    mlp = Trainer(TrainSettings(problem={"name": "lq"}, kind="mlp", arch=TINY, horizons=(2, 4), batch=8))
    mlp.run(2, quiet=True)
    return {"rmpc": rmpc, "mlp": mlp}


@pytest.fixture(scope="module")
def trained(tmp_path_factory, trainers):
    """Their checkpoints, ``rmpc.pt`` and ``mlp.pt``."""
    root = tmp_path_factory.mktemp("registry")
    for kind, trainer in trainers.items():
        save_checkpoint(root / f"{kind}.pt", trainer.checkpoint())
    return root


def test_rmpc_spec_loads_the_same_controls_as_the_trainer_had(trained, trainers, lq):
    policy = harness.load_policy(f"rmpc:{trained / 'rmpc.pt'}")
    assert isinstance(policy, RMPCPolicy) and isinstance(policy, Policy)
    assert policy.max_cycles == 4 and policy.problem.spec == lq.spec
    x0, ref = sample_points(lq, 16, horizon=4)
    in_memory = trainers["rmpc"].policy().controls(x0, ref)
    np.testing.assert_array_equal(policy.controls(x0, ref), in_memory)
    np.testing.assert_array_equal(
        load_policy(f"rmpc:{trained / 'rmpc.pt'}", "lq").controls(x0, ref), in_memory
    )
    # the comparison can tell networks apart: an untrained one of the same shape answers otherwise
    torch.manual_seed(0)
    fresh = Trainer(TrainSettings(problem={"name": "lq"}, arch=TINY, horizons=(4,), batch=8)).policy()
    assert np.abs(fresh.controls(x0, ref) - in_memory).max() > 1e-4


def test_mlp_answers_only_for_its_own_horizons(trained, trainers, lq):
    policy = load_policy(f"mlp:{trained / 'mlp.pt'}")
    assert isinstance(policy, MLPPolicy) and policy.max_cycles == 4
    x0, ref = sample_points(lq, 5, horizon=4)
    u = policy.controls(x0, ref)
    np.testing.assert_array_equal(u, trainers["mlp"].policy().controls(x0, ref))
    assert np.all(np.isnan(u[:, [0, 2]])) and np.all(np.isfinite(u[:, [1, 3]]))
    assert np.all(np.abs(u[:, [1, 3]]) <= lq.u_max)
    np.testing.assert_array_equal(policy.controls(x0, ref[:, :2])[:, 1], u[:, 1])


def test_unknown_spec_lists_the_available_kinds():
    with pytest.raises(PolicyError) as err:
        load_policy("neural:thing.pt")
    for kind in ("rmpc", "mlp", "onnx", "casadi", "solver"):
        assert kind in str(err.value)
    assert {"rmpc", "mlp", "onnx", "casadi"} <= set(available_policies())


@pytest.fixture
def user_module(monkeypatch):
    module = types.ModuleType("my_pkg.policies")
    module.make = lambda problem: load_policy("zero", problem)
    module.loader = lambda arg, problem: load_policy("zero", problem)
    monkeypatch.setitem(sys.modules, "my_pkg.policies", module)
    return module


def test_user_factory_by_module_path(lq, user_module):
    assert load_policy("my_pkg.policies:make", lq).name == "zero"


def test_third_party_kinds_register_through_the_entry_point_group(lq, user_module, monkeypatch):
    import harness.policies as policies

    point = EntryPoint(name="mine", value="my_pkg.policies:loader", group="harness.policies")
    monkeypatch.setattr(
        policies, "entry_points", lambda group: [point] if group == "harness.policies" else []
    )
    assert "mine" in available_policies()
    assert load_policy("mine:anything", lq).name == "zero"


@pytest.mark.parametrize("kind", ["rmpc", "mlp", "onnx", "casadi"])
def test_specs_with_a_missing_file_raise(tmp_path, kind):
    with pytest.raises(PolicyError, match="does not exist"):
        load_policy(f"{kind}:{tmp_path / 'nothing'}")
    with pytest.raises(PolicyError, match="needs a file"):
        load_policy(f"{kind}:")


@pytest.mark.parametrize("kind, package", [("onnx", "onnxruntime"), ("casadi", "casadi")])
def test_a_backend_whose_package_cannot_be_imported_names_it(tmp_path, monkeypatch, kind, package):
    monkeypatch.setitem(sys.modules, package, None)  # makes `import package` raise ImportError
    with pytest.raises(PolicyError, match=f"policy kind '{kind}' needs the {package} package"):
        load_policy(f"{kind}:{tmp_path / 'policy'}")


def test_checkpoint_of_another_problem_is_refused(trained):
    with pytest.raises(CheckpointError, match="trained for problem"):
        load_policy(f"rmpc:{trained / 'rmpc.pt'}", "vehicle")
    with pytest.raises(CheckpointError, match="trained for problem"):
        load_policy(f"rmpc:{trained / 'rmpc.pt'}", "lq:mass=1650")


def test_checkpoint_of_another_kind_is_refused(trained):
    with pytest.raises(CheckpointError, match="'mlp' policy"):
        load_policy(f"rmpc:{trained / 'mlp.pt'}")


def test_checkpoint_whose_weights_do_not_fit_its_architecture_is_refused(trained, tmp_path):
    ckpt = load_checkpoint(trained / "rmpc.pt")
    ckpt.config["arch"]["hidden"] = 7  # a consistent, sealed file describing another architecture
    save_checkpoint(tmp_path / "other.pt", ckpt)
    with pytest.raises(CheckpointError, match="do not match the stored architecture"):
        load_policy(f"rmpc:{tmp_path / 'other.pt'}")


def test_truncated_checkpoint_is_refused(trained, tmp_path):
    data = (trained / "rmpc.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable"):
        load_policy(f"rmpc:{tmp_path / 'cut.pt'}")


def test_edited_config_or_weights_fail_the_integrity_check(trained, tmp_path):
    payload = torch.load(trained / "rmpc.pt", weights_only=True)
    config = json.loads(payload["config"])
    config["problem"]["params"]["mass"] = 1650.0
    torch.save({**payload, "config": json.dumps(config, sort_keys=True)}, tmp_path / "config.pt")
    weights = {k: v.clone() for k, v in payload["weights"].items()}
    weights["gru.weight_hh_l0"][0, 0] += 1e-3
    torch.save({**payload, "weights": weights}, tmp_path / "weights.pt")
    for name in ("config.pt", "weights.pt"):
        with pytest.raises(CheckpointError, match="integrity"):
            load_policy(f"rmpc:{tmp_path / name}")


class Payload:
    """Stands in for arbitrary pickled code: it must never be unpickled."""


def test_a_pickle_with_objects_is_never_unpickled(tmp_path):
    torch.save({"config": "{}", "digest": "", "weights": {}, "x": Payload()}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_policy(f"rmpc:{tmp_path / 'evil.pt'}")


def test_cli_exits_2_on_a_bad_checkpoint(trained, tmp_path):
    (tmp_path / "cut.pt").write_bytes((trained / "rmpc.pt").read_bytes()[:100])
    argv = [
        "export",
        "--policy",
        f"rmpc:{tmp_path / 'cut.pt'}",
        "--format",
        "onnx",
        "--out",
        str(tmp_path / "x"),
    ]
    res = CliRunner().invoke(main, argv)
    assert res.exit_code == 2 and "not a readable harness checkpoint" in res.output
    assert len(res.output.strip().splitlines()) == 1
