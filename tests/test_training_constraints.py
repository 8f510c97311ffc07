"""Training objectives with path constraints and terminal costs, checked against hand computations
on the double integrator (``v_i = v_0 + i dt a`` under a constant control ``a``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from harness.policies.base import PolicyError
from harness.policies.checkpoint import load_checkpoint, save_checkpoint
from harness.policies.mlp import MLPBank
from harness.policies.rmpc import Arch, build_net
from harness.policies.training import (
    CONSTRAINT_PENALTY,
    Trainer,
    TrainSettings,
    constraint_violation,
    mlp_objective,
    rollout_cost,
    rollout_terms,
)

from harness.cli import main
from harness.problems import DoubleIntegrator

N = 5
A = 0.5  # the constant control of every hand computation
TINY = Arch(hidden=4, head=(4,), activation="relu")


class WithTerminal(DoubleIntegrator):
    """The double integrator plus ``V_f = 10 (p_N - r_N)^2 + v_N^2`` (no built-in has one yet)."""

    def terminal_cost(self, x_last, r_last, ops):
        p, v = ops.split(x_last)
        (r,) = ops.split(r_last)
        return 10.0 * (p - r) ** 2 + v**2


def constant(layer: torch.nn.Linear) -> None:
    """Make ``layer`` (a network's output layer) give ``atanh(A)``: the control is ``A`` everywhere."""
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.fill_(math.atanh(A))


def constant_net(problem):
    net = build_net(problem, TINY).double()
    constant(net.head[-1])
    return net


def batch(v0: list[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows ``x0 = (0.3, v0)`` with references ``r_i = 0.1 i``."""
    x0 = torch.tensor([[0.3, v] for v in v0], dtype=torch.float64)
    ref = (0.1 * torch.arange(1, N + 1, dtype=torch.float64)).expand(len(v0), N).unsqueeze(-1)
    return x0, ref.contiguous()


def by_hand(pb, x0: torch.Tensor, ref: torch.Tensor, first: int = 1, last: int = N) -> dict[str, np.ndarray]:
    """Stage-cost sum, terminal cost, squared violations and their d/d(bias) for steps first..last
    under ``u = A``, from the closed-form double-integrator states."""
    p0, v0 = x0[:, 0].numpy(), x0[:, 1].numpy()
    r, dt, w = ref[:, :, 0].numpy(), pb.dt, pb.params
    stage = np.zeros(len(p0))
    violation, dviolation = np.zeros(len(p0)), np.zeros(len(p0))
    for k in range(1, last - first + 2):  # k steps taken, the k-th is step i = first - 1 + k
        t = k * dt
        p, v = p0 + t * v0 + t**2 / 2 * A, v0 + t * A
        stage += (p - r[:, first - 2 + k]) ** 2 + w.w_v * v**2 + w.w_u * A**2
        excess = np.maximum(v - w.v_max, 0.0)  # the -v <= v_max side never binds here
        violation += excess**2
        dviolation += 2 * excess * t * (1 - A**2)  # d/db with a = tanh(b), mid 0, half 1
    terminal = 10.0 * (p - r[:, last - 1]) ** 2 + v**2
    return {"stage": stage, "terminal": terminal, "violation": violation, "dviolation": dviolation}


def test_the_penalty_is_zero_for_a_feasible_rollout_and_equals_the_hand_computation():
    pb = DoubleIntegrator()
    net = constant_net(pb)
    x0, ref = batch([0.5, -0.9])  # v_5 = 0.75 and -0.65: inside |v| <= 1
    cost, violation, _ = rollout_terms(net, pb, x0, ref, None)
    assert torch.equal(violation, torch.zeros(2))
    assert torch.equal(rollout_cost(net, pb, x0, ref, None, penalty=1e3), cost)
    np.testing.assert_allclose(cost.detach().numpy(), by_hand(pb, x0, ref)["stage"], rtol=1e-12)


def test_a_violating_rollout_is_penalised_and_the_gradient_flows():
    pb = DoubleIntegrator()
    net = constant_net(pb)
    x0, ref = batch([0.5, 0.95])  # row 2 reaches v = 1.2 > 1 from step 2 on
    hand = by_hand(pb, x0, ref)
    cost, violation, _ = rollout_terms(net, pb, x0, ref, None)
    assert violation[0] == 0 and violation[1] > 0
    np.testing.assert_allclose(violation.detach().numpy(), hand["violation"], rtol=1e-12)
    penalised = rollout_cost(net, pb, x0, ref, None, penalty=1e3)
    np.testing.assert_allclose((penalised - cost).detach().numpy(), 1e3 * hand["violation"], rtol=1e-12)
    violation.sum().backward()
    grad = net.head[-1].bias.grad
    assert grad is not None and float(grad.abs()) > 0
    np.testing.assert_allclose(float(grad), hand["dviolation"].sum(), rtol=1e-9)


def test_constraint_violation_is_zero_without_constraints():
    from harness.problems import LinearVehicle

    pb = LinearVehicle()
    x = torch.randn(3, pb.n_x)
    assert torch.equal(constraint_violation(pb, x, torch.ones(3, pb.n_u)), torch.zeros(3))


def test_the_terminal_cost_enters_the_rollout_cost_also_for_late_starts():
    pb = WithTerminal()
    net = constant_net(pb)
    x0, ref = batch([0.2, -0.4])
    cost, _, _ = rollout_terms(net, pb, x0, ref, None)
    hand = by_hand(pb, x0, ref)
    np.testing.assert_allclose(cost.detach().numpy(), hand["stage"] + hand["terminal"], rtol=1e-12)
    # balanced restarts: a row that starts at step 3 still ends, and pays V_f, at step N
    late, _, _ = rollout_terms(net, pb, x0, ref, torch.tensor([1, 3]))
    hand_late = by_hand(pb, x0[1:], ref[1:], first=3)
    np.testing.assert_allclose(late[0].item(), cost[0].item(), rtol=1e-12)
    np.testing.assert_allclose(
        late[1].item(), (hand_late["stage"] + hand_late["terminal"]).item(), rtol=1e-12
    )


def test_the_mlp_objective_adds_the_terminal_cost_and_the_penalty():
    pb = WithTerminal()
    bank = MLPBank(pb, [2, N], TINY).double()
    for net in bank.nets.values():
        constant(net.body[-1])
    x0, ref = batch([0.5, 0.95])
    got = mlp_objective(bank, pb, x0, ref, penalty=1e3)
    want = 0.0
    for n in (2, N):
        hand = by_hand(pb, x0, ref, last=n)
        want += float(np.mean(hand["stage"] + hand["terminal"] + 1e3 * hand["violation"]))
    assert by_hand(pb, x0, ref)["violation"][1] > 0  # the penalty is part of what is compared
    np.testing.assert_allclose(got.item(), want, rtol=1e-12)


def settings(**kw) -> TrainSettings:
    base = dict(problem={"name": "double_integrator"}, arch=TINY, horizons=(3,), batch=8, seed=2)
    return TrainSettings(**{**base, **kw})


def test_the_penalty_setting_is_checked_and_defaults_to_the_documented_weight():
    assert settings().constraint_penalty == CONSTRAINT_PENALTY == 1e3
    for bad in (-1.0, float("nan"), float("inf"), "10"):
        with pytest.raises(PolicyError, match="constraint penalty"):
            settings(constraint_penalty=bad)


def test_a_checkpoint_from_before_the_penalty_resumes_without_it(tmp_path):
    """Old runs trained without the penalty (and stored no u_min): they resume with 0, exactly."""
    trainer = Trainer(settings())
    trainer.run(2, quiet=True)
    old = trainer.checkpoint()
    del old.config["training"]["constraint_penalty"]
    del old.weights["u_min"]
    save_checkpoint(tmp_path / "old.pt", old)
    resumed = Trainer.resume(tmp_path / "old.pt")
    assert resumed.settings.constraint_penalty == 0.0 and resumed.iteration == 2
    resumed.run(3, quiet=True)
    assert resumed.iteration == 3


def test_cli_records_the_penalty_and_refuses_another_on_resume(tmp_path):
    out = tmp_path / "p.pt"
    common = ["-q", "train", "--problem", "double_integrator", "--arch", "gru=4,head=4x1", "--batch", "8"]
    first = [*common, "--horizon", "3", "--iterations", "2", "--constraint-penalty", "50", "--out", str(out)]
    res = CliRunner().invoke(main, first)
    assert res.exit_code == 0, res.output
    assert load_checkpoint(out).config["training"]["constraint_penalty"] == 50.0
    again = [*common, "--iterations", "3", "--resume", str(out)]
    res = CliRunner().invoke(main, [*again, "--constraint-penalty", "0"])
    assert res.exit_code == 2 and "--constraint-penalty" in res.output
    res = CliRunner().invoke(main, again)  # without the option the stored weight is kept
    assert res.exit_code == 0, res.output
    assert load_checkpoint(out).config["training"]["constraint_penalty"] == 50.0


def test_the_trainer_loss_adds_its_penalty_times_the_mean_violation_over_the_cost_scale():
    trainers = [Trainer(settings(constraint_penalty=rho)) for rho in (0.0, 1e3)]  # same seed, same net
    x0, ref = (t.float() for t in batch([0.5, 0.95]))
    for trainer in trainers:
        constant(trainer.net.head[-1])
    _, violation, _ = rollout_terms(trainers[0].net, trainers[0].problem, x0, ref[:, :3], None)
    assert violation[1] > 0
    plain, penalised = (float(t.loss(x0, ref[:, :3], None).detach()) for t in trainers)
    scale = trainers[0].settings.loss_scale
    assert scale == trainers[1].settings.loss_scale and scale != 1.0
    assert penalised - plain == pytest.approx(1e3 * float(violation.mean()) / scale, rel=1e-5)


def test_a_margin_tightens_every_constraint_by_its_share_of_the_scale():
    from harness.policies.training import constraint_excess

    pb = DoubleIntegrator()
    x = torch.tensor([[0.0, 0.99], [0.0, 0.5], [0.0, -1.2]], dtype=torch.float64)
    u = torch.zeros(3, 1, dtype=torch.float64)
    plain, tight = constraint_excess(pb, x, u), constraint_excess(pb, x, u, margin=0.02)
    torch.testing.assert_close(plain, torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.2]], dtype=torch.float64))
    torch.testing.assert_close(
        tight, torch.tensor([[0.01, 0.0], [0.0, 0.0], [0.0, 0.22]], dtype=torch.float64)
    )


def test_augmented_lagrangian_multipliers_rise_with_the_excess_and_enter_the_loss():
    x0, ref = (t.float() for t in batch([0.5, 0.95]))  # row 2 violates v <= 1
    al = Trainer(settings(constraint_method="augmented-lagrangian"))
    plain = Trainer(settings())
    assert plain.multipliers is None and torch.equal(al.multipliers, torch.zeros(2))
    for trainer in (al, plain):
        constant(trainer.net.head[-1])
    al.multipliers = torch.tensor([3.0, 0.0])
    rollout = rollout_terms(al.net, al.problem, x0, ref[:, :3], None)
    assert rollout.excess[1, 0] > 0 and torch.all(rollout.excess[:, 1] == 0)
    gap = float(al.loss(x0, ref[:, :3], None) - plain.loss(x0, ref[:, :3], None))
    assert gap == pytest.approx(3.0 * float(rollout.excess[:, 0].mean()) / al.settings.loss_scale, rel=1e-5)
    before = al.multipliers.clone()
    al.step()
    moved = al.multipliers - before
    assert torch.all(moved >= 0)
    torch.testing.assert_close(moved, al.settings.constraint_penalty / 50 * al.excess)


def test_a_resumed_augmented_lagrangian_run_continues_its_multipliers_exactly(tmp_path):
    s = settings(constraint_method="augmented-lagrangian", lr=1e-2, batch=32)
    straight = Trainer(s)
    straight.run(12, quiet=True)
    first = Trainer(s)
    first.run(6, quiet=True, checkpoint_path=tmp_path / "a.pt")
    resumed = Trainer.resume(tmp_path / "a.pt")
    assert torch.equal(resumed.multipliers, first.multipliers) and float(first.multipliers.sum()) > 0
    resumed.run(12, quiet=True)
    assert torch.equal(resumed.multipliers, straight.multipliers)
    for a, b in zip(resumed.net.parameters(), straight.net.parameters(), strict=True):
        assert torch.equal(a, b)
