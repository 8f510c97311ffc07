"""First-control sensitivities of certified labels (implicit function theorem) and the Sobolev term."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from harness.policies.training import label_jacobians, sobolev_objective, tails
from harness.solvers import get_solver
from harness.solvers.certificate import primal_scale
from harness.solvers.sensitivity import Sensitivity

from harness.problems import get_problem
from harness.sampling import make_sampler


def central_differences(solver, pb, x0, ref, n, sol):
    """``du0/dx0`` by re-solving at ``x0 +- eps e_i`` from the label (tight tolerance)."""
    fd = np.zeros((pb.n_u, pb.n_x))
    width = pb.x0_high - pb.x0_low
    for i in range(pb.n_x):
        e = np.zeros(pb.n_x)
        e[i] = 1e-6 * max(width[i], 1e-3)
        fd[:, i] = (solver.solve(x0 + e, ref, n, sol).u[0] - solver.solve(x0 - e, ref, n, sol).u[0]) / (
            2 * e[i]
        )
    return fd


@pytest.mark.parametrize(
    "name, n", [("vehicle", 8), ("cartpole", 8), ("quadrotor", 4), ("double_integrator", 15)]
)
def test_sensitivities_match_central_differences_of_resolved_labels(name, n):
    """The planted control is the finite difference itself: a wrong active set, a missing mixed
    derivative or a sign error in the multipliers moves the answer far beyond 1e-5."""
    pb = get_problem(name)
    solver = get_solver("ipopt", pb, {"tol": 1e-12})
    sens = Sensitivity(pb)
    x0s, refs = make_sampler(pb, n_ref=n).draw(np.random.default_rng(1), 12)
    checked, moved, constrained = 0, 0, 0
    width = pb.x0_high - pb.x0_low
    for x0, ref in zip(x0s, refs, strict=True):
        sol = solver.solve(x0, ref, n)
        assert sol.verdict == "optimal"
        jac = sens.first_control(x0, ref, sol.u)
        if not np.all(np.isfinite(jac)):
            continue  # degenerate: no derivative (counted below)
        fd = central_differences(solver, pb, x0, ref, n, sol)
        # in control ranges per box width, the units of a Sobolev loss
        scaled = np.abs(jac - fd) * width / (pb.u_max - pb.u_min)[:, None]
        assert scaled.max() < 1e-5, (jac, fd)
        checked += 1
        moved += bool(np.abs(jac).max() > 0)
        if pb.n_h:
            h = sens._functions(n)[0](sol.u.T, x0, ref[:n].T)[2]
            constrained += bool(np.any(np.ravel(h) / np.tile(primal_scale(pb.constraint_scale), n) >= -1e-5))
        if checked >= 3 and moved and (constrained or not pb.n_h):
            break
    assert checked >= 3 and moved >= 1
    if pb.n_h:  # the active path constraints' branch was exercised
        assert constrained >= 1


def test_a_point_that_is_not_optimal_has_no_sensitivity():
    """Away from a KKT point the multipliers have the wrong sign or the bounds' pull is gone."""
    pb = get_problem("double_integrator")
    solver = get_solver("ipopt", pb, {"tol": 1e-12})
    x0s, refs = make_sampler(pb, n_ref=15).draw(np.random.default_rng(1), 1)
    sol = solver.solve(x0s[0], refs[0], 15)
    sens = Sensitivity(pb)
    assert np.all(np.isfinite(sens.first_control(x0s[0], refs[0], sol.u)))
    assert np.all(np.isnan(sens.first_control(x0s[0], refs[0], -sol.u)))
    assert np.all(np.isnan(sens.first_control(x0s[0], np.full_like(refs[0], np.nan), sol.u)))


class Linear(torch.nn.Module):
    """``u^c = A_c x0`` for every cycle c: its Jacobian is known."""

    def __init__(self, n_x: int, n_u: int, cycles: int) -> None:
        super().__init__()
        self.a = torch.nn.Parameter(torch.randn(cycles, n_u, n_x))

    def forward(self, x0, ref):
        return torch.einsum("cij,bj->bci", self.a, x0)


def test_the_sobolev_term_compares_the_derivative_at_each_rows_horizon():
    torch.manual_seed(0)
    net = Linear(3, 2, 5)
    x0, ref, v = torch.randn(8, 3), torch.zeros(8, 5, 1), torch.randn(8, 3)
    horizon = torch.tensor([1, 2, 3, 4, 5, 1, 2, 3])
    span = torch.ones(2)
    own = net.a.detach()[horizon - 1]
    assert sobolev_objective(net, x0, ref, horizon, own, v, span, "absolute").item() == pytest.approx(
        0, abs=1e-6
    )
    other = net.a.detach()[(horizon % 5)]  # another horizon's derivative: planted mismatch
    assert sobolev_objective(net, x0, ref, horizon, other, v, span, "absolute").item() > 0.1
    term = sobolev_objective(net, x0, ref, horizon, torch.zeros_like(own), v, span, "squared")
    term.backward()  # differentiable in the weights
    assert net.a.grad is not None and net.a.grad.abs().sum() > 0


def test_label_jacobians_cover_the_labels_and_their_tails(tmp_path):
    from harness.dataset import build_dataset, load_dataset

    pb = get_problem("vehicle")
    build_dataset(tmp_path / "d", "vehicle", horizons=[3, 5], samples=3, seed=0, workers=1, progress=False)
    data = load_dataset(tmp_path / "d", problem=pb)
    base = label_jacobians(pb, data)
    both = label_jacobians(pb, data, with_tails=True)
    assert sorted(np.unique(base.horizon)) == [3, 5] and len(base.x0) == 6  # the vehicle: none degenerate
    n_tails = sum(int(ok.sum()) for _, _, ok, *_ in tails(np.asarray(data.ref), data.x, data.u))
    assert len(both.x0) == 6 + n_tails == 6 + 3 * (2 + 4)
    sens = Sensitivity(pb)
    i = len(both.x0) - 1  # the last tail: of N = 5 at k = 4, a 1-step problem
    assert both.horizon[i] == 1
    x_k, u_k = data.x[5][-1, 4], data.u[5][-1, 4:]
    np.testing.assert_allclose(both.jac[i], sens.first_control(x_k, both.ref[i], u_k), atol=1e-12)


def test_train_refuses_a_sobolev_term_without_imitation(tmp_path):
    from click.testing import CliRunner

    from harness.cli import main

    args = [
        "--quiet",
        "train",
        "--problem",
        "double_integrator",
        "--iterations",
        "1",
        "--imitation-sobolev",
        "1",
    ]
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "p.pt")])
    assert res.exit_code == 2 and "--imitation-sobolev adds a term to imitation" in res.output, res.output
    assert not (tmp_path / "p.pt").exists()


def test_sobolev_rows_are_the_horizons_the_policy_learns_and_pooled_references_agree(tmp_path):
    """A dataset labelled beyond the policy's N, pooled with a shorter one, trains (it crashed)."""
    from harness.policies.training import Trainer, TrainSettings

    from harness.dataset import build_dataset

    for name, n in (("long", 15), ("short", 10)):
        build_dataset(tmp_path / name, "double_integrator", horizons=range(1, n + 1), samples=3, seed=0,
                      workers=1, progress=False)  # fmt: skip
    pb = get_problem("double_integrator")
    for kind, horizons in (("rmpc", (10,)), ("mlp", (5, 10))):
        settings = TrainSettings(
            problem=pb.spec, kind=kind, horizons=horizons, objective="imitation", batch=16,
            dataset=(str(tmp_path / "long"), str(tmp_path / "short")), imitation_sobolev=0.1,
            imitation_tails=True,
        )  # fmt: skip
        trainer = Trainer(settings)
        assert set(trainer.jacobians.horizon) <= set(horizons if kind == "mlp" else range(1, 11))
        assert trainer.jacobians.ref.shape[1] == 10
        trainer.step()
