"""cartpole against renderings of its own: energy and momentum by hand, the upright linearisation
derived on paper, acados' weights, the solvers against each other, closed loops and a dataset.

fatrop widens the force bound by 1e-8 of it (8e-7 N), which clipped and re-rolled through the
unstable pendulum cost its saturated solutions the certificate: its NLP gets the bound narrowed
by as much, and it is certified where it agrees with ipopt. CasADi's sqpmethod cannot convexify
this NLP's Hessian, so the problem runs it without convexification (``CartPole.solver_options``)."""

import math

import casadi
import numpy as np
import pytest
import torch
from harness.solvers import get_solver

from harness import load_dataset
from harness.dataset import build_dataset
from harness.ops import casadi_ops, numpy_ops, torch_ops
from harness.parallel import cached_solver
from harness.problems import get_problem
from harness.problems.base import integrate
from harness.sampling import make_sampler
from harness.simulation import MPCController, model_step, simulate

M, m, L, G = 1.0, 0.1, 0.8, 9.81  # acados' pendulum_model.py


@pytest.fixture(scope="module")
def cartpole():
    return get_problem("cartpole")


@pytest.fixture(scope="module")
def points(cartpole):
    """Four sampled points of the default sampler, with N_max references each."""
    return make_sampler(cartpole, None, cartpole.N_max).sample(0, range(4))


@pytest.fixture(scope="module")
def ipopt(cartpole):
    return cached_solver(cartpole.spec, "ipopt")


@pytest.fixture(scope="module")
def fatrop(cartpole):
    return cached_solver(cartpole.spec, "fatrop")


def energy(x):
    """Kinetic plus potential energy, the ball at ``(p - l sin(theta), l cos(theta))``."""
    _, theta, v, omega = np.moveaxis(x, -1, 0)
    ball_vx = v - L * np.cos(theta) * omega
    ball_vy = -L * np.sin(theta) * omega
    return 0.5 * M * v**2 + 0.5 * m * (ball_vx**2 + ball_vy**2) + m * G * L * np.cos(theta)


def fine_rk4(cartpole, x0, force, seconds, h=1e-3):
    """States every ``h`` s of RK4 with a constant force (a reference integration, not ``step``)."""
    xs, x, u = [np.asarray(x0, dtype=float)], np.asarray(x0, dtype=float), np.array([force])
    for _ in range(round(seconds / h)):
        x = integrate(cartpole.derivative, x, u, h, "rk4", 1, numpy_ops)
        xs.append(x)
    return np.array(xs)


def test_unforced_motion_keeps_energy_and_momentum(cartpole):
    """A frictionless cart-pole conserves energy and horizontal momentum: a sign error in any
    term of acados' equations (or the wrong theta convention) breaks one of them."""
    x = fine_rk4(cartpole, [0.0, 1.0, 0.5, 2.0], 0.0, 2.0)
    e = energy(x)
    momentum = (M + m) * x[:, 2] - m * L * np.cos(x[:, 1]) * x[:, 3]
    assert np.ptp(m * G * L * np.cos(x[:, 1])) > 0.5 * e[0]  # the pole really swings
    np.testing.assert_allclose(e, e[0], rtol=1e-9)
    np.testing.assert_allclose(momentum, momentum[0], rtol=0, atol=1e-10)


def test_force_does_work_on_the_cart(cartpole):
    """With a constant force F on the cart, ``E(t) - E(0) = F (p(t) - p(0))``."""
    x = fine_rk4(cartpole, [0.0, 0.3, 0.0, 0.0], 5.0, 1.0)
    np.testing.assert_allclose(energy(x) - energy(x[0]), 5.0 * (x[:, 0] - x[0, 0]), rtol=0, atol=1e-9)


def jacobians(fn, n_x, n_u, x, u):
    """``(df/dx, df/du)`` of an ops-written ``fn(x, u, ops)`` at ``(x, u)``, through CasADi."""
    xs, us = casadi.SX.sym("x", n_x), casadi.SX.sym("u", n_u)
    f = fn(xs, us, casadi_ops)
    jac = casadi.Function("j", [xs, us], [casadi.jacobian(f, xs), casadi.jacobian(f, us)])
    return [np.asarray(j) for j in jac(x, u)]


@pytest.mark.parametrize("p0", [0.0, 0.7])
def test_linearisation_upright_is_hand_derived(cartpole, p0):
    """At rest upright (any cart position), from the Lagrangian on paper:
    ``v' = (m g theta + F) / M``, ``omega' = ((M + m) g theta + F) / (l M)``."""
    a_hand = np.array(
        [
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.981, 0.0, 0.0],  # m g / M
            [0.0, 13.48875, 0.0, 0.0],  # (M + m) g / (l M)
        ]
    )
    b_hand = np.array([[0.0], [0.0], [1.0], [1.25]])  # 1 / M, 1 / (l M)
    x_eq = np.array([p0, 0.0, 0.0, 0.0])
    a, b = jacobians(cartpole.derivative, 4, 1, x_eq, 0.0)
    np.testing.assert_allclose(a, a_hand, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b, b_hand, rtol=1e-12, atol=1e-12)
    # at an equilibrium one RK4 step is exactly the degree-4 Taylor polynomial of exp(A dt)
    a_step, b_step = jacobians(cartpole.step, 4, 1, x_eq, 0.0)
    h = 0.05
    powers = [np.linalg.matrix_power(a_hand * h, k) / math.factorial(k) for k in range(5)]
    np.testing.assert_allclose(a_step, sum(powers), rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        b_step, h * sum(p / (k + 1) for k, p in enumerate(powers[:4])) @ b_hand, atol=1e-12
    )


def test_metadata_is_acados(cartpole):
    assert (cartpole.dt, cartpole.integrator, cartpole.substeps, cartpole.N_max) == (0.05, "rk4", 1, 20)
    assert cartpole.u_max.tolist() == [80.0] and cartpole.u_min.tolist() == [-80.0]
    assert "examples/acados_python/pendulum_on_cart/common/pendulum_model.py" in cartpole.source
    x = np.array([0.3, -0.2, 0.5, 1.5])
    expected = 1e3 * (0.3 - 0.1) ** 2 + 1e3 * 0.04 + 1e-2 * 0.25 + 1e-2 * 2.25 + 1e-2 * 49.0
    assert cartpole.utility(x, np.array([0.1]), np.array([7.0]), numpy_ops) == pytest.approx(
        expected, rel=1e-14
    )


def test_backends_agree(cartpole):
    rng = np.random.default_rng(1)
    x = rng.uniform(cartpole.x0_low, cartpole.x0_high, size=(5, 4))
    u = rng.uniform(-80, 80, size=(5, 1))
    x_np = cartpole.step(x, u, numpy_ops)
    x_t = cartpole.step(torch.tensor(x), torch.tensor(u), torch_ops()).numpy()
    x_ca = np.stack([np.asarray(cartpole.casadi_step(x[i], u[i])).ravel() for i in range(5)])
    np.testing.assert_allclose(x_t, x_np, rtol=0, atol=1e-12)
    np.testing.assert_allclose(x_ca, x_np, rtol=0, atol=1e-12)


def test_ipopt_and_fatrop_agree(cartpole, points, ipopt, fatrop):
    """Both interior-point solvers reach the same u0 (to 1e-6 N) at N_max; ipopt is certified."""
    x0, ref = points
    for i in range(len(x0)):
        a = ipopt.solve(x0[i], ref[i], cartpole.N_max)
        b = fatrop.solve(x0[i], ref[i], cartpole.N_max)
        assert a.verdict == "optimal" and b.success, (a.certificate, b.status)
        assert abs(a.u[0, 0] - b.u[0, 0]) <= 1e-6


def test_fatrop_is_certified_where_it_agrees_with_ipopt(cartpole, points, ipopt, fatrop):
    """Three of the four points saturate |F| <= 80 (the points where the clipped fatrop solutions
    were not certified); every one is the same optimum as ipopt's and certified."""
    x0, ref = points
    saturated = 0
    for i in range(len(x0)):
        a = ipopt.solve(x0[i], ref[i], cartpole.N_max)
        b = fatrop.solve(x0[i], ref[i], cartpole.N_max)
        assert abs(b.cost - a.cost) <= 1e-9 * max(1.0, abs(a.cost)), (a.cost, b.cost)
        assert a.certified and b.certified, (a.certificate, b.certificate)
        saturated += np.any(np.abs(b.u) >= 80 * (1 - 1e-9))
    assert saturated == 3


def test_sqpmethod_agrees_with_ipopt(cartpole, points, ipopt):
    """With the problem's own sqpmethod options (no convexification: eigen-reflect stalls here)."""
    sqp = get_solver("sqpmethod", cartpole)
    x0, ref = points
    sol = sqp.solve(x0[0], ref[0], cartpole.N_max)
    assert sol.certified and abs(sol.u[0, 0] - ipopt.solve(x0[0], ref[0], cartpole.N_max).u[0, 0]) <= 1e-6


def closed_loop(cartpole, solver, x0, r, steps, horizon):
    """States of exact MPC at ``horizon`` on the model, tracking the constant set-point ``r``."""
    mpc = MPCController(solver)
    refs = np.full((steps + horizon + 1, 1), r)
    return simulate(mpc, model_step(cartpole), x0, refs, steps, horizon).x[0], mpc.failures


def test_n_max_is_long_enough_to_catch_the_pole(cartpole, ipopt):
    """From a corner of the sampler's box (falling away, set-point 2 m off), MPC at N_max = 20
    brings the pole up and the cart home within 3 s; at N = 10 (0.5 s) it does not."""
    x0, r = np.array([-1.0, -0.4, -1.0, -1.0]), 1.0
    x, failures = closed_loop(cartpole, ipopt, x0, r, 60, cartpole.N_max)
    assert failures == 0
    assert abs(x[-1, 0] - r) < 1e-2 and abs(x[-1, 1]) < 1e-2
    short, _ = closed_loop(cartpole, ipopt, x0, r, 60, 10)
    assert abs(short[-1, 0] - r) > 0.1


def test_small_dataset_builds(tmp_path, cartpole):
    path = tmp_path / "cartpole"
    summary = build_dataset(
        path, problem="cartpole", samples=3, horizons=[1, 2, 20], workers=1, progress=False
    )
    assert summary["rows"] == 9 and summary["failures"] == {"ipopt": {}}
    data = load_dataset(path)
    x0, ref = make_sampler(cartpole, None, 20).sample(0, range(3))
    np.testing.assert_array_equal(data.x0, x0)
    assert np.all(data.ref == data.ref[:, :1]) and np.all(np.abs(data.ref) <= 1)  # constant set-points
    for n in data.horizons:
        assert data.success[n].all() and np.all(np.abs(data.u[n]) <= 80)
        np.testing.assert_allclose(data.x[n], cartpole.rollout(data.x0, data.u[n]), atol=1e-9)
