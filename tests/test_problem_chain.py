"""acados' chain of masses against an independent rendering: the rest state as the minimum of a
hand-written potential energy, energy balance by autograd, the 3-mass accelerations by hand; and
the exact solvers, which must agree on it."""

import numpy as np
import pytest
import torch
from harness.solvers import get_solver
from scipy.optimize import minimize

from harness.dataset import build_dataset
from harness.ops import casadi_ops, numpy_ops, torch_ops
from harness.problems import Chain, ProblemError, get_problem
from harness.sampling import make_sampler

#: sqpmethod with the problem's own defaults (Chain.solver_options: no convexification)
SQP_PLAIN: dict = {}


@pytest.fixture(scope="module")
def chain():
    return get_problem("chain")


def energy(pb: Chain, x: torch.Tensor) -> torch.Tensor:
    """Mechanical energy per unit mass, written from the physics alone: springs ``D/2 (|d| - L)^2``,
    gravity ``g z`` on the free balls, their kinetic energy; the end is moved, not free."""
    p, free = pb.params, pb.n_free
    balls = torch.cat([torch.zeros(1, 3, dtype=x.dtype), x[: 3 * free + 3].reshape(free + 1, 3)])
    stretch = torch.linalg.norm(balls[1:] - balls[:-1], dim=1) - p.L
    velocity = x[3 * free + 3 :]
    return 0.5 * p.D / p.m * (stretch**2).sum() + p.g * balls[1:-1, 2].sum() + 0.5 * (velocity**2).sum()


def energy_minimum(pb: Chain) -> np.ndarray:
    """The free balls' positions at the minimum of :func:`energy` (end held at its target), by a
    trust-region Newton method from the straight line between the ends."""
    free = pb.n_free
    fixed = torch.cat([torch.tensor(pb.end_position), torch.zeros(3 * free, dtype=torch.float64)])

    def potential(pos: torch.Tensor) -> torch.Tensor:
        return energy(pb, torch.cat([pos, fixed]))

    def grad(pos: np.ndarray) -> np.ndarray:
        pos = torch.tensor(pos, requires_grad=True)
        return torch.autograd.grad(potential(pos), pos)[0].numpy()

    def hess(pos: np.ndarray) -> np.ndarray:
        return torch.autograd.functional.hessian(potential, torch.tensor(pos)).numpy()

    line = np.outer(np.arange(1, free + 1) / (free + 1), pb.end_position).reshape(-1)
    res = minimize(
        lambda pos: float(potential(torch.tensor(pos))), line, jac=grad, hess=hess, method="trust-exact"
    )
    assert res.success, res.message
    pos = res.x
    for _ in range(3):  # Newton steps from there: the gradient to round-off
        pos = pos - np.linalg.solve(hess(pos), grad(pos))
    assert np.max(np.abs(grad(pos))) < 1e-12
    assert np.min(np.linalg.eigvalsh(hess(pos))) > 0  # a minimum: the stable, hanging chain
    return pos


@pytest.mark.parametrize("masses", [3, 4, 6])
def test_rest_state_is_the_energy_minimum_and_an_equilibrium(masses):
    pb = get_problem(f"chain:masses={masses}")
    free = pb.n_free
    np.testing.assert_allclose(pb.rest_state[: 3 * free], energy_minimum(pb), atol=1e-7)
    assert np.max(np.abs(pb.derivative(pb.rest_state, np.zeros(3), numpy_ops))) < 1e-12
    np.testing.assert_allclose(pb.rest_state[3 * free : 3 * free + 3], pb.end_position)
    assert np.all(pb.rest_state[2 : 3 * free : 3] < 0)  # the free balls hang below the ends


def test_power_balance():
    """``dE/dt`` along ``derivative`` is the power the moved end puts in: 0 with the end held."""
    pb = get_problem("chain:masses=4")
    rng = np.random.default_rng(0)
    end = slice(3 * pb.n_free, 3 * pb.n_free + 3)
    for _ in range(5):
        x = torch.tensor(rng.uniform(pb.x0_low, pb.x0_high), requires_grad=True)
        (grad,) = torch.autograd.grad(energy(pb, x), x)
        for u in (torch.zeros(3, dtype=torch.float64), torch.tensor(rng.uniform(-1, 1, 3))):
            power = grad @ pb.derivative(x.detach(), u, torch_ops())
            assert float(power - grad[end] @ u) == pytest.approx(0.0, abs=1e-9 * float(grad.norm()))


def test_three_masses_by_hand(chain):
    """One free ball between the wall and the end: the acados state layout and forces, by hand."""
    p = chain.params
    rng = np.random.default_rng(1)
    x = rng.uniform(chain.x0_low, chain.x0_high)
    u = rng.uniform(-1, 1, 3)
    p1, p2, v1 = x[:3], x[3:6], x[6:]
    k = p.D / p.m
    a1 = -k * (1 - p.L / np.linalg.norm(p1)) * p1 + k * (1 - p.L / np.linalg.norm(p2 - p1)) * (p2 - p1)
    a1[2] -= p.g
    np.testing.assert_allclose(chain.derivative(x, u, numpy_ops), np.concatenate([v1, u, a1]), rtol=1e-13)
    assert chain.state_names[:6] == ("x1", "y1", "z1", "x2", "y2", "z2")


def test_example_parameters(chain):
    """acados' ``get_chain_params``, the bounds of ``main.py``, ERK4 with two steps per 0.2 s."""
    p = chain.params
    assert (p.m, p.D, p.L, p.dt, p.u_max, p.w_u) == (0.033, 1.0, 0.033, 0.2, 1.0, 0.01)
    np.testing.assert_array_equal(chain.u_min, -np.ones(3))
    assert (chain.integrator, chain.substeps) == ("rk4", 2)
    np.testing.assert_allclose(chain.end_position, [6 * 0.033 * 2, 0, 0])


@pytest.mark.parametrize("masses", [3, 4, 5, 6])
def test_n_x_grows_with_the_masses(masses):
    pb = get_problem(f"chain:masses={masses}")
    assert pb.n_x == 6 * masses - 9 == len(pb.state_names) == len(pb.state_units)
    assert pb.x0_low.shape == pb.x0_high.shape == (pb.n_x,)
    x0 = make_sampler(pb, None, 4).sample(0, [0])[0][0]
    assert pb.step(x0, np.zeros(3), numpy_ops).shape == (pb.n_x,)
    assert pb.casadi_step.size1_out(0) == pb.n_x
    assert pb.with_params(masses=masses + 1).n_x == pb.n_x + 6


@pytest.mark.parametrize("spec", ["chain:masses=2", "chain:masses=3.5", "chain:masses=-1"])
def test_bad_mass_counts_are_refused(spec):
    with pytest.raises(ProblemError, match="masses must be an integer >= 3"):
        get_problem(spec)


def test_targets_are_the_rest_state_turned_and_steady(chain):
    """The reference turns the rest state about the vertical axis: still a steady state, zero cost."""
    rest = chain.rest_state[: 3 * chain.n_free + 3].reshape(-1, 3)
    for psi in (-0.5, 0.3):
        target = np.array(chain.target(psi, numpy_ops) + [0.0] * (3 * chain.n_free))
        balls = target[: rest.size].reshape(-1, 3)
        np.testing.assert_allclose(np.arctan2(balls[:, 1], balls[:, 0]), psi)
        np.testing.assert_allclose(np.hypot(balls[:, 0], balls[:, 1]), np.hypot(rest[:, 0], rest[:, 1]))
        np.testing.assert_array_equal(balls[:, 2], rest[:, 2])
        assert np.max(np.abs(chain.derivative(target, np.zeros(3), numpy_ops))) < 1e-12
        assert chain.utility(target, np.array([psi]), np.zeros(3), numpy_ops) == pytest.approx(0, abs=1e-24)
        assert chain.utility(chain.rest_state, np.array([psi]), np.zeros(3), numpy_ops) > 1e-3


def test_backends_agree(chain):
    rng = np.random.default_rng(2)
    x, u, r = rng.uniform(chain.x0_low, chain.x0_high), rng.uniform(-1, 1, 3), np.array([0.2])
    x_np = chain.step(x, u, numpy_ops)
    np.testing.assert_allclose(np.asarray(chain.casadi_step(x, u)).ravel(), x_np, rtol=0, atol=1e-12)
    x_t = chain.step(torch.tensor(x), torch.tensor(u), torch_ops()).numpy()
    np.testing.assert_allclose(x_t, x_np, rtol=0, atol=1e-12)
    l_np = chain.utility(x_np, r, u, numpy_ops)
    assert float(chain.casadi_utility(x_np, r, u)) == pytest.approx(l_np, rel=1e-13)
    assert float(chain.utility(x_np, r, u, casadi_ops)) == pytest.approx(l_np, rel=1e-13)


def assert_exact_solvers_agree(problem, points, horizon, options, tol=1e-6):
    """Every solver in ``options`` (name -> options) certifies every point, and its ``u_0`` is the
    first solver's to ``tol``."""
    x0, ref = points
    first = {}
    for name, opts in options.items():
        solver = get_solver(name, problem, opts)
        for i in range(len(x0)):
            sol = solver.solve(x0[i], ref[i], horizon)
            assert sol.verdict == "optimal", (name, i, sol.status, sol.certificate)
            first.setdefault(i, sol.u[0])
            assert np.max(np.abs(sol.u[0] - first[i])) <= tol, (name, i, sol.u[0], first[i])


def test_exact_solvers_agree_at_n_max(chain):
    points = make_sampler(chain, None, chain.N_max).sample(0, range(3))
    solvers = {"ipopt": {}, "fatrop": {}, "sqpmethod": SQP_PLAIN}
    assert_exact_solvers_agree(chain, points, chain.N_max, solvers)


def test_exact_solvers_agree_with_five_masses():
    pb = get_problem("chain:masses=5")
    points = make_sampler(pb, None, 10).sample(1, range(2))
    assert_exact_solvers_agree(pb, points, 10, {"ipopt": {}, "fatrop": {}, "sqpmethod": SQP_PLAIN})


def build_small_dataset(problem: str, out, horizons=range(1, 5), samples=3) -> dict:
    """A few samples for a few horizons, in-process; every row must be certified."""
    summary = build_dataset(
        out, problem=problem, samples=samples, horizons=horizons, workers=1, progress=False
    )
    assert summary["complete"] and summary["rows"] == samples * len(horizons), summary
    assert summary["failures"] == {"ipopt": {}}, summary["failures"]
    return summary


def test_a_small_dataset_builds(tmp_path):
    build_small_dataset("chain", tmp_path / "chain")
