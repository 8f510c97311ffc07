"""The rpg_mpc quadrotor against closed forms (hover, free fall, a pure yaw turn) and an independent
rotation library (scipy), and the exact solvers, which must agree on it."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from harness.ops import casadi_ops, numpy_ops, torch_ops
from harness.problems import ProblemError, get_problem
from harness.sampling import make_sampler
from tests.test_problem_chain import SQP_PLAIN, assert_exact_solvers_agree, build_small_dataset

G = 9.8066


@pytest.fixture(scope="module")
def quad():
    return get_problem("quadrotor")


def random_unit_quaternions(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def state(p, q, v):
    return np.concatenate([p, q, v], axis=-1)


def test_hover_is_an_equilibrium_at_any_heading(quad):
    for yaw in (0.0, 0.7, -2.5):
        x = state([0.3, -1.0, 2.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], [0, 0, 0])
        assert np.max(np.abs(quad.derivative(x, quad.hover_input, numpy_ops))) < 1e-15
        np.testing.assert_allclose(quad.step(x, quad.hover_input, numpy_ops), x, rtol=0, atol=1e-15)


def test_free_fall_under_zero_thrust_is_the_parabola(quad):
    """With no thrust, attitude and rates do not matter: p0 + v0 t - g t^2 / 2 e_z (RK4 is exact)."""
    rng = np.random.default_rng(0)
    q = random_unit_quaternions(rng, 1)[0]
    x0 = state(rng.uniform(-1, 1, 3), q, rng.uniform(-1, 1, 3))
    u = np.tile([0.0, 2.0, -1.0, 0.5], (15, 1))
    x = quad.rollout(x0, u)
    t = np.arange(16)[:, None] * quad.dt
    gravity = np.array([0.0, 0.0, -G])
    np.testing.assert_allclose(x[:, :3], x0[:3] + x0[7:] * t + 0.5 * gravity * t**2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(x[:, 7:], x0[7:] + gravity * t, rtol=0, atol=1e-12)


def test_a_pure_yaw_rate_keeps_the_position_and_the_quaternion_norm(quad):
    """Hover thrust and a yaw rate: the quadrotor turns on the spot, q = (cos(wt/2), 0, 0, sin(wt/2))."""
    wz, n = 1.0, quad.N_max
    x0 = state([0.5, -0.2, 1.0], [1, 0, 0, 0], [0, 0, 0])
    x = quad.rollout(x0, np.tile([1.0, 0.0, 0.0, wz], (n, 1)))
    np.testing.assert_allclose(x[:, :3] - x0[:3], 0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(x[:, 7:], 0, rtol=0, atol=1e-14)
    t = np.arange(n + 1) * quad.dt
    exact = np.stack([np.cos(wz * t / 2), 0 * t, 0 * t, np.sin(wz * t / 2)], axis=1)
    h = wz * quad.dt / 2  # RK4: local error ~h^5/120 in q, norm change ~h^6/144 per step
    np.testing.assert_allclose(x[:, 3:7], exact, rtol=0, atol=n * h**5 / 60)
    assert np.max(np.abs(np.linalg.norm(x[:, 3:7], axis=1) - 1)) < n * h**6 / 72


def test_the_norm_drifts_below_1e_6_per_step_at_the_rate_bounds(quad):
    rng = np.random.default_rng(1)
    for q in random_unit_quaternions(rng, 5):
        x1 = quad.step(state([0, 0, 0], q, [0, 0, 0]), quad.u_max, numpy_ops)
        assert 0 < 1 - np.linalg.norm(x1[3:7]) < 1e-6


def test_thrust_points_along_the_body_z_axis_of_q_over_its_norm(quad):
    """The translational acceleration against scipy's rotation, for unit and non-unit q alike."""
    rng = np.random.default_rng(2)
    for q in random_unit_quaternions(rng, 5):
        thrust = rng.uniform(0.3, 2.0)
        expected = G * thrust * Rotation.from_quat([*q[1:], q[0]]).apply([0, 0, 1]) - [0, 0, G]
        for scale in (1.0, 1.3):
            x = state([0, 0, 0], scale * q, [0, 0, 0])
            acc = quad.derivative(x, np.array([thrust, 0.1, -0.2, 0.3]), numpy_ops)[7:]
            np.testing.assert_allclose(acc, expected, rtol=0, atol=1e-12)


def test_rates_are_body_rates(quad):
    """One step with constant rates turns q by exp(w dt) on the right (body frame), to RK4 accuracy."""
    rng = np.random.default_rng(3)
    for q in random_unit_quaternions(rng, 5):
        w = rng.uniform(quad.u_min[1:], quad.u_max[1:])
        q1 = quad.step(state([0, 0, 0], q, [0, 0, 0]), np.array([1.0, *w]), numpy_ops)[3:7]
        turned = (Rotation.from_quat([*q[1:], q[0]]) * Rotation.from_rotvec(w * quad.dt)).as_quat()
        exact = np.array([turned[3], *turned[:3]])
        exact *= np.sign(exact @ q1)  # q and -q are the same attitude
        h = np.linalg.norm(w) * quad.dt / 2
        np.testing.assert_allclose(q1, exact, rtol=0, atol=h**5 / 60)


def test_rpg_bounds_and_weights(quad):
    np.testing.assert_allclose(G * quad.u_min[0], 2.0)
    np.testing.assert_allclose(G * quad.u_max[0], 20.0)
    np.testing.assert_array_equal(quad.u_max[1:], [3, 3, 1])
    np.testing.assert_array_equal(quad.u_min[1:], [-3, -3, -1])
    p = quad.params
    rpg = {"xy": 200, "z": 500, "att": 50, "vel": 10, "input": 0.1}  # mpc_params.h defaults
    assert (p.w_z, p.w_q, p.w_v, p.w_w) == pytest.approx(
        (rpg["z"] / rpg["xy"], rpg["att"] / rpg["xy"], rpg["vel"] / rpg["xy"], rpg["input"] / rpg["xy"])
    )
    assert p.w_T == pytest.approx(rpg["input"] / rpg["xy"] * G**2)  # on the thrust in hover units
    hover = state([0.1, 0.2, 0.3], [1, 0, 0, 0], [0, 0, 0])
    assert quad.utility(hover, hover[:3], quad.hover_input, numpy_ops) == 0


def test_bad_thrust_bounds_are_refused():
    with pytest.raises(ProblemError, match="thrust_min < thrust_max"):
        get_problem("quadrotor:thrust_min=25")


def test_backends_agree(quad):
    rng = np.random.default_rng(4)
    x = rng.uniform(quad.x0_low, quad.x0_high)
    u, r = rng.uniform(quad.u_min, quad.u_max), rng.uniform(-1, 1, 3)
    x_np = quad.step(x, u, numpy_ops)
    np.testing.assert_allclose(np.asarray(quad.casadi_step(x, u)).ravel(), x_np, rtol=0, atol=1e-12)
    x_t = quad.step(torch.tensor(x), torch.tensor(u), torch_ops()).numpy()
    np.testing.assert_allclose(x_t, x_np, rtol=0, atol=1e-12)
    l_np = quad.utility(x_np, r, u, numpy_ops)
    assert float(quad.utility(x_np, r, u, casadi_ops)) == pytest.approx(l_np, rel=1e-13)


def test_exact_solvers_agree(quad):
    """ipopt, fatrop and sqpmethod at N = 10 (sqpmethod's unconvexified QPs take ~10 s at N_max);
    ipopt also certifies the same points at N_max."""
    points = make_sampler(quad, None, quad.N_max).sample(0, range(3))
    assert_exact_solvers_agree(quad, points, 10, {"ipopt": {}, "fatrop": {}, "sqpmethod": SQP_PLAIN})
    assert_exact_solvers_agree(quad, points, quad.N_max, {"ipopt": {}})


def test_a_small_dataset_builds(tmp_path):
    summary = build_small_dataset("quadrotor", tmp_path / "quad", horizons=[1, 5, 20])
    assert summary["problem"]["name"] == "quadrotor"
