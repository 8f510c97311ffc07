"""cstr against do-mpc's model typed out again here (integrated by scipy's Radau), the solvers
against each other on sampled and state-constrained points, reachable set-points, a dataset."""

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from harness import load_dataset
from harness.dataset import build_dataset
from harness.ops import numpy_ops, torch_ops
from harness.parallel import cached_solver
from harness.problems import get_problem
from harness.sampling import make_sampler
from harness.simulation import MPCController, model_step, simulate

SOLVERS = ("ipopt", "fatrop", "sqpmethod")
DO_MPC_X0 = np.array([0.8, 0.5, 134.14, 130.0])  # examples/CSTR/main.py
STATE_RANGE = np.array([1.9, 1.9, 90.0, 90.0])  # widths of do-mpc's state bounds


def do_mpc_rhs(t, x, f, q_kj):
    """do-mpc's ``examples/CSTR/template_model.py``, literally: hours, Q_dot in kJ/h, alpha = beta = 1."""
    c_a, c_b, t_r, t_k = x
    k_1 = 1.287e12 * np.exp(-9758.3 / (t_r + 273.15))
    k_2 = 1.287e12 * np.exp(-9758.3 / (t_r + 273.15))
    k_3 = 9.043e9 * np.exp(-8560.0 / (t_r + 273.15))
    t_dif = t_r - t_k
    return [
        f * ((5.7 + 4.5) / 2.0 - c_a) - k_1 * c_a - k_3 * c_a**2,
        -f * c_b + k_1 * c_a - k_2 * c_b,
        (k_1 * c_a * 4.2 + k_2 * c_b * -11.0 + k_3 * c_a**2 * -41.85) / (-0.9342 * 3.01)
        + f * (130.0 - t_r)
        + (4032.0 * 0.215 * -t_dif) / (0.9342 * 3.01 * 10.01),
        (q_kj + 4032.0 * 0.215 * t_dif) / (5.0 * 2.0),
    ]


@pytest.fixture(scope="module")
def cstr():
    return get_problem("cstr")


@pytest.fixture(scope="module")
def solvers(cstr):
    """Shared with the dataset build below (same process): each N_max NLP is built once."""
    return {name: cached_solver(cstr.spec, name) for name in SOLVERS}


def test_one_period_matches_radau(cstr):
    """One period of ``step`` (4 RK4 steps, seconds, MJ/h) against do-mpc's equations integrated
    over t_step = 0.005 h by Radau at rtol 1e-10: within 1e-5 of each state's range (6.7e-6
    measured; 2 RK4 steps give 1.3e-4)."""
    rng = np.random.default_rng(0)
    x0 = np.vstack([DO_MPC_X0, rng.uniform(cstr.x0_low, cstr.x0_high, size=(6, 4))])
    u = np.vstack([[30.0, -6.0], rng.uniform(cstr.u_min, cstr.u_max, size=(6, 2))])
    for x, (f, q) in zip(x0, u, strict=True):
        ref = solve_ivp(
            do_mpc_rhs, (0.0, 0.005), x, method="Radau", rtol=1e-10, atol=1e-12, args=(f, q * 1e3)
        )
        assert ref.success
        error = np.abs(cstr.step(x, np.array([f, q]), numpy_ops) - ref.y[:, -1]) / STATE_RANGE
        assert error.max() < 1e-5, (x, f, q, error)


def test_do_mpc_bounds_and_units(cstr):
    assert cstr.dt == pytest.approx(18.0) and cstr.N_max == 20
    assert cstr.u_min.tolist() == [5.0, -8.5] and cstr.u_max.tolist() == [100.0, 0.0]
    assert not np.allclose(cstr.u_min, -cstr.u_max)
    h = cstr.constraints(np.array([0.1, 2.0, 140.0, 50.0]), np.zeros(2), numpy_ops)
    np.testing.assert_allclose(h, [0, -1, -1, 0, -1, 0, 0, -1], atol=1e-15)  # every bound on its edge
    assert np.all(cstr.constraints(DO_MPC_X0, np.zeros(2), numpy_ops) < 0)
    assert cstr.constraints(np.array([0.8, 0.5, 141.0, 130.0]), np.zeros(2), numpy_ops)[5] > 0  # T_R > 140
    assert "examples/CSTR/template_model.py" in cstr.source and "template_mpc.py" in cstr.source


def test_backends_agree(cstr):
    rng = np.random.default_rng(1)
    x = rng.uniform(cstr.x0_low, cstr.x0_high, size=(5, 4))
    u = rng.uniform(cstr.u_min, cstr.u_max, size=(5, 2))
    x_np = cstr.step(x, u, numpy_ops)
    x_t = cstr.step(torch.tensor(x), torch.tensor(u), torch_ops()).numpy()
    x_ca = np.stack([np.asarray(cstr.casadi_step(x[i], u[i])).ravel() for i in range(5)])
    np.testing.assert_allclose(x_t, x_np, rtol=1e-13, atol=1e-10)
    np.testing.assert_allclose(x_ca, x_np, rtol=1e-13, atol=1e-10)
    r = np.array([[0.7]] * 5)
    np.testing.assert_allclose(
        cstr.utility(torch.tensor(x_np), torch.tensor(r), torch.tensor(u), torch_ops()).numpy(),
        cstr.utility(x_np, r, u, numpy_ops),
        rtol=1e-13,
    )


def agree(cstr, solvers, x0, ref):
    """Every solver certified at N_max, u0 within 1e-6 of each input's range of ipopt's."""
    sols = {name: s.solve(x0, ref, cstr.N_max) for name, s in solvers.items()}
    for name, sol in sols.items():
        assert sol.verdict == "optimal", (name, sol.status, sol.certificate)
        gap = np.abs(sol.u[0] - sols["ipopt"].u[0]) / (cstr.u_max - cstr.u_min)
        assert gap.max() <= 1e-6, (name, sol.u[0], sols["ipopt"].u[0])
    return sols["ipopt"]


def test_solvers_agree_on_sampled_points(cstr, solvers):
    x0, ref = make_sampler(cstr, None, cstr.N_max).sample(0, range(2))
    for i in range(2):
        agree(cstr, solvers, x0[i], ref[i])


def test_solvers_agree_where_a_state_bound_decides_u0(cstr, solvers):
    """From do-mpc's initial state towards C_b = 0.9 the feed pulse is cut by C_a <= 2 at x_1,
    not by F <= 100: the path constraint is active at the first step."""
    sol = agree(cstr, solvers, DO_MPC_X0, np.full((cstr.N_max, 1), 0.9))
    h = cstr.path_constraints(sol.x, sol.u)
    assert h[0, 1] > -1e-6 and np.all(h[0, [0, 2, 3, 4, 5, 6, 7]] < -1e-2)
    assert sol.u[0, 0] < 100.0 - 1.0


@pytest.mark.parametrize("corner, r", [("high", 0.5), ("low", 0.9)])
def test_set_points_at_the_ends_of_the_range_are_reached(cstr, solvers, corner, r):
    """MPC at N_max from the far corner of the sampler's box settles within 5e-3 mol/l of the
    range's extreme set-points in 12 steps (3.6 min), every bound kept (the regulariser's offset
    is 1e-3 at 0.5 and 2.5e-3 at 0.9)."""
    x0 = cstr.x0_high if corner == "high" else cstr.x0_low  # C_b = 0.6 above 0.5, 0.4 below 0.9
    mpc = MPCController(solvers["ipopt"])
    run = simulate(mpc, model_step(cstr), x0, np.full((40, 1), r), 12, cstr.N_max)
    x = run.x[0]
    assert mpc.failures == 0
    assert abs(x[-1, 1] - r) < 5e-3
    assert np.all(cstr.path_constraints(x, run.u[0]) <= 1e-9)


def test_small_dataset_builds(tmp_path, cstr):
    path = tmp_path / "cstr"
    summary = build_dataset(path, problem="cstr", samples=3, horizons=[1, 2, 20], workers=1, progress=False)
    assert summary["rows"] == 9 and summary["failures"] == {"ipopt": {}}
    data = load_dataset(path)
    assert np.all((data.x0 >= cstr.x0_low) & (data.x0 <= cstr.x0_high))
    assert np.all((data.ref >= 0.5) & (data.ref <= 0.9)) and np.all(data.ref == data.ref[:, :1])
    for n in data.horizons:
        assert np.all((data.u[n] >= cstr.u_min) & (data.u[n] <= cstr.u_max))
        assert np.all(cstr.path_constraints(data.x[n], data.u[n]) <= 1e-9)
