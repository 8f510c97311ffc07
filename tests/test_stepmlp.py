"""The step-indexed MLP baseline: its two code paths agree, it is causal in the references, its
controls stay in an asymmetric box, and ``harness train --policy stepmlp`` trains, saves, loads
and resumes it exactly with RMPC's own objectives."""

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from harness.policies import load_policy
from harness.policies.base import PolicyError
from harness.policies.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from harness.policies.rmpc import Arch
from harness.policies.stepmlp import StepMLPPolicy, build_stepmlp
from harness.policies.training import Evaluator, Trainer

from harness.cli import main
from harness.problems import get_problem
from tests import test_training
from tests.conftest import sample_points
from tests.test_training import held_out_cost, settings

ARCH = Arch(hidden=8, head=(16, 16), activation="tanh")
#: the imitation dataset of tests/test_training.py (lq, horizons 1..3, 8 points)
lq_dataset = test_training.lq_dataset


@pytest.fixture(scope="module")
def policy(vehicle):
    torch.manual_seed(3)
    return StepMLPPolicy(build_stepmlp(vehicle, ARCH, 15), vehicle)


def tensors(*arrays):
    return [torch.tensor(a, dtype=torch.float32) for a in arrays]


def test_forward_column_c_is_last_on_the_first_c_references(policy, vehicle):
    """The batched path (B * C rows) and the per-horizon path training uses give the same pi^c."""
    x0, ref = tensors(*sample_points(vehicle, 16, horizon=15, seed=4))
    with torch.no_grad():
        full = policy.net(x0, ref)
        assert full.shape == (16, 15, 1) and policy.net(x0, ref[:, :7]).shape == (16, 7, 1)
        for c in range(1, 16):
            torch.testing.assert_close(full[:, c - 1], policy.net.last(x0, ref[:, :c]), rtol=0, atol=1e-6)
    assert policy.max_cycles == 15 and policy.squashed


def test_anytime_column_c_depends_only_on_the_first_c_references(policy, vehicle):
    x0, ref = sample_points(vehicle, 8, horizon=15, seed=5)
    full = policy.controls(x0, ref)
    for c in (1, 2, 7, 15):
        np.testing.assert_allclose(policy.controls(x0, ref[:, :c]), full[:, :c], rtol=0, atol=1e-6)
    changed = ref.copy()
    changed[:, 3:] += 1.0
    moved = policy.controls(x0, changed)
    np.testing.assert_array_equal(moved[:, :3], full[:, :3])
    assert np.all(np.abs(moved[:, 3:] - full[:, 3:]) > 0)  # and columns >= 4 do see r_4


def test_the_horizon_is_an_input(policy):
    """References at the box centre normalise to the padding (0), so only k tells the columns apart."""
    box = policy.net.box
    x0 = np.zeros((4, 4))
    ref = np.full((4, 15, 1), (box["r_low"][0] + box["r_high"][0]) / 2)
    u = policy.controls(x0, ref)
    assert np.all(np.abs(u[:, 1:] - u[:, :-1]) > 0)


def test_more_columns_than_n_max_are_refused(policy, vehicle):
    x0, ref = sample_points(vehicle, 2, horizon=16, seed=6)
    with pytest.raises(PolicyError, match="1..15"):
        policy.net(*tensors(x0, ref))
    with pytest.raises(PolicyError, match="1..15 cycles"):
        policy.controls(x0, ref)


def test_outputs_stay_in_an_asymmetric_box_for_huge_inputs():
    """The network's own output (before the policy's clip) is in ``[u_min, u_max]`` of the cstr."""
    cstr = get_problem("cstr")
    assert np.any(cstr.u_min != -cstr.u_max)
    torch.manual_seed(0)
    net = build_stepmlp(cstr, ARCH, 6)
    rng = np.random.default_rng(7)
    x0 = rng.choice([-1e6, 1e6], size=(64, cstr.n_x)) * rng.random((64, cstr.n_x))
    ref = rng.choice([-1e6, 1e6], size=(64, 6, cstr.n_r))
    with torch.no_grad():
        u = net(*tensors(x0, ref)).double().numpy()
    slack = 1e-6 * (cstr.u_max - cstr.u_min)  # float32 rounding of mid + half tanh
    assert np.all(np.isfinite(u))
    assert np.all(u >= cstr.u_min - slack) and np.all(u <= cstr.u_max + slack)
    assert np.any(u[..., 0] < (cstr.u_min[0] + cstr.u_max[0]) / 2)  # not a one-sided accident


@pytest.mark.parametrize("objective", ["paper", "balanced"])
def test_rmpc_objectives_train_it_on_a_tiny_budget(objective):
    trainer = Trainer(settings(kind="stepmlp", objective=objective))
    before = held_out_cost(trainer)
    trainer.run(60, quiet=True)
    after = held_out_cost(trainer)
    assert after < 0.8 * before, (before, after)


def test_imitation_fits_the_dataset_controls(lq_dataset):
    trainer = Trainer(settings(kind="stepmlp", horizons=(3,), objective="imitation", dataset=str(lq_dataset)))
    fit = Evaluator.from_dataset(lq_dataset, trainer.problem)
    before = fit(trainer.policy())
    trainer.run(60, quiet=True)
    after = fit(trainer.policy())
    assert set(after) == {1, 2, 3}
    for n in after:
        assert after[n] < 0.5 * before[n], (n, before, after)


def test_resume_reproduces_an_uninterrupted_run_exactly(tmp_path):
    straight = Trainer(settings(kind="stepmlp", objective="balanced"))
    straight.run(8, quiet=True)
    first = Trainer(settings(kind="stepmlp", objective="balanced"))
    first.run(3, quiet=True, checkpoint_path=tmp_path / "half.pt")
    resumed = Trainer.resume(tmp_path / "half.pt")
    assert resumed.iteration == 3 and resumed.settings.kind == "stepmlp"
    resumed.run(8, quiet=True)
    for (name, a), b in zip(
        straight.net.state_dict().items(), resumed.net.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    assert resumed.rng.bit_generator.state == straight.rng.bit_generator.state


def test_one_n_max_only():
    with pytest.raises(PolicyError, match="stepmlp trains one N_max"):
        settings(kind="stepmlp", horizons=(3, 5))


# -- the command and the spec ------------------------------------------------------------------------

TRAIN = ["-q", "train", "--policy", "stepmlp", "--problem", "double_integrator", "--arch", "small"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("stepmlp") / "di.pt"
    res = CliRunner().invoke(
        main, [*TRAIN, "--iterations", "30", "--objective", "balanced", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "30 in total" in res.output
    return out


def test_cli_writes_a_checkpoint_the_stepmlp_spec_loads(trained):
    policy = load_policy(f"stepmlp:{trained}")
    assert isinstance(policy, StepMLPPolicy) and policy.name == f"stepmlp:{trained}"
    assert (policy.max_cycles, policy.problem.name) == (15, "double_integrator")
    assert load_checkpoint(trained).config["horizon"] == 15
    x0, ref = sample_points(policy.problem, 5, horizon=15)
    np.testing.assert_array_equal(
        policy.controls(x0, ref), Trainer.resume(trained).policy().controls(x0, ref)
    )


def test_cli_resume_continues_and_refuses_another_kind(trained, tmp_path):
    out = tmp_path / "more.pt"
    res = CliRunner().invoke(
        main, ["-q", "train", "--resume", str(trained), "--iterations", "32", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "32 in total" in res.output and Trainer.resume(out).settings.kind == "stepmlp"
    clash = CliRunner().invoke(main, ["train", "--resume", str(trained), "--policy", "rmpc"])
    assert clash.exit_code == 2 and "--policy" in clash.output


def test_a_checkpoint_of_another_kind_is_refused_in_one_line(tmp_path):
    rmpc = save_checkpoint(tmp_path / "rmpc.pt", Trainer(settings()).checkpoint())
    with pytest.raises(CheckpointError, match="holds a 'rmpc' policy, not 'stepmlp'") as err:
        load_policy(f"stepmlp:{rmpc}")
    assert len(str(err.value).splitlines()) == 1
    step = save_checkpoint(tmp_path / "step.pt", Trainer(settings(kind="stepmlp")).checkpoint())
    with pytest.raises(CheckpointError, match="holds a 'stepmlp' policy, not 'rmpc'"):
        load_policy(f"rmpc:{step}")


@pytest.mark.parametrize(
    "horizon, match", [(None, "missing"), ("5", "an integer"), (0, ">= 1"), (4, "weights")]
)
def test_a_bad_horizon_field_is_a_one_line_error(tmp_path, horizon, match):
    ckpt = Trainer(settings(kind="stepmlp")).checkpoint()
    config = {k: v for k, v in ckpt.config.items() if k != "horizon"}
    if horizon is not None:
        config["horizon"] = horizon
    path = save_checkpoint(tmp_path / "bad.pt", Checkpoint(config, ckpt.weights))
    with pytest.raises(CheckpointError, match=match) as err:
        load_policy(f"stepmlp:{path}")
    assert len(str(err.value).splitlines()) == 1


def test_export_refuses_it_naming_what_it_exports(trained, tmp_path):
    res = CliRunner().invoke(
        main, ["export", "--policy", f"stepmlp:{trained}", "--format", "onnx", "--out", str(tmp_path / "x")]
    )
    assert res.exit_code == 2 and "rmpc:PATH" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1
