"""acados' pendulum on a cart: stabilise the pole upright while the cart tracks a position.

The dynamics are ``export_pendulum_ode_model`` of acados' ``pendulum_model.py``, term for term:
states ``[p, theta, v, omega]`` with ``theta = 0`` upright and the pole's mass at
``(p - l sin(theta), l cos(theta))`` (a positive force tips it towards positive theta), force
``|F| <= 80 N``, one classical RK4 step per ``dt = 0.05 s`` (as acados'
``export_pendulum_ode_model_with_discrete_rk4``; its minimal example has ``Tf = 1 s`` over
``N = 20`` shooting intervals). The stage cost has the minimal example's weights,
with the cart position measured from the reference::

    l(x_i, r_i, u_{i-1}) = 1e3 (p_i - r_i)^2 + 1e3 theta_i^2 + 1e-2 v_i^2 + 1e-2 omega_i^2 + 1e-2 F^2

(acados writes ``2 diag(...)``, the same minimiser). ``N_max = 20`` is acados' own horizon,
1 s. From the worst corner of the sampled box (pole at -0.4 rad and falling, cart moving away
from a set-point 2 m off) the closed loop at N = 20 catches the pole and parks the cart within
1 mm in 3 s; N = 15 (0.75 s) still does, N = 10 (0.5 s) leaves the cart 0.5 m short and
N = 5 loses the pole. 20 keeps a margin over the shortest horizon that works.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from harness.ops import Ops
from harness.problems.base import ContinuousTimeProblem, Params, param


@dataclasses.dataclass(frozen=True)
class CartPoleParams(Params):
    """The accelerations divide by ``m_cart + m sin^2(theta)`` and by ``l``: ``m_cart, l > 0``."""

    m_cart: float = param(1.0, ge=1e-3, le=1e3)  # cart mass [kg]
    m: float = param(0.1, ge=0, le=100)  # pole (ball) mass [kg]
    g: float = param(9.81, ge=0, le=100)  # [m/s^2]
    l: float = param(0.8, ge=1e-3, le=1e3)  # rod length [m]
    F_max: float = param(80.0, ge=0.1, le=1e5)  # |F| <= F_max [N]
    dt: float = param(0.05, ge=1e-4, le=1)  # sampling period [s]
    w_p: float = param(1e3, ge=0, le=1e6)
    w_theta: float = param(1e3, ge=0, le=1e6)
    w_v: float = param(1e-2, ge=0, le=10)
    w_omega: float = param(1e-2, ge=0, le=10)
    w_u: float = param(1e-2, ge=0, le=10)


class CartPole(ContinuousTimeProblem):
    name = "cartpole"
    #: CasADi's eigen-reflect convexification stalls on this Hessian (max_iter_eig, no status);
    #: without it sqpmethod certifies 10 of 12 sampled N_max solves (8 are ipopt's optimum, the
    #: rest other local optima of this nonconvex problem)
    solver_options = {"sqpmethod": {"convexify_strategy": "none"}}
    n_x = 4
    n_u = 1
    state_names = ("p", "theta", "v", "omega")
    state_units = ("m", "rad", "m/s", "rad/s")
    control_names = ("F",)
    control_units = ("N",)
    reference_names = ("p_ref",)
    integrator = "rk4"
    substeps = 1
    N_max = 20
    sampler_file = "cartpole.toml"
    closed_loop_reference = "constant:value=0.5"
    source = (
        "acados, examples/acados_python/pendulum_on_cart/common/pendulum_model.py "
        "(export_pendulum_ode_model); weights and the bound F_max = 80 N from "
        "examples/acados_python/getting_started/minimal_example_ocp.py"
    )
    x0_low = np.array([-1.0, -0.4, -1.0, -1.0])
    x0_high = np.array([1.0, 0.4, 1.0, 1.0])
    ref_low = -1.0
    ref_high = 1.0

    params_type = CartPoleParams

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.params.F_max])

    def derivative(self, x: Any, u: Any, ops: Ops) -> Any:
        """acados' ``f_expl``: cart and pole accelerations over ``M + m - m cos^2(theta)``."""
        p = self.params
        _, theta, v, omega = ops.split(x)
        (force,) = ops.split(u)
        cos_t, sin_t = ops.cos(theta), ops.sin(theta)
        den = p.m_cart + p.m - p.m * cos_t * cos_t
        return ops.join(
            [
                v,
                omega,
                (-p.m * p.l * sin_t * omega * omega + p.m * p.g * cos_t * sin_t + force) / den,
                (-p.m * p.l * cos_t * sin_t * omega * omega + force * cos_t + (p.m_cart + p.m) * p.g * sin_t)
                / (p.l * den),
            ]
        )

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        p = self.params
        pos, theta, v, omega = ops.split(x_next)
        (ref,) = ops.split(r)
        (force,) = ops.split(u)
        return (
            p.w_p * (pos - ref) ** 2
            + p.w_theta * theta**2
            + p.w_v * v**2
            + p.w_omega * omega**2
            + p.w_u * force**2
        )
