"""A rigid-body quadrotor (collective thrust and body rates) tracking a position reference.

The 10-state model of uzh-rpg/rpg_mpc, ``model/quadrotor_model_thrustrates.cpp`` (Falanga,
Foehn, Lu, Scaramuzza, "PAMPC: Perception-Aware Model Predictive Control for Quadrotors",
IROS 2018; the MPC of the rpg quadrotor stack)::

    x = [p (3), q = (q_w, q_x, q_y, q_z), v (3)],  u = [T, w_x, w_y, w_z]
    dp/dt = v,   dq/dt = q (x) (0, w) / 2,   dv/dt = g T R(q) e_z - g e_z

with ``w`` the body rates [rad/s] and ``T`` the collective thrust in units of the hover thrust
(rpg's mass-normalised thrust ``g T`` [m/s^2] divided by ``g``: the same model, but a control of
order one, so a solver's relative bound tolerance stays within the certificate's absolute one).
Bounds from that file: ``2 <= g T <= 20`` m/s^2 (thrust is never negative: asymmetric bounds),
``|w_x|, |w_y| <= 3``, ``|w_z| <= 1``; ``g = 9.8066``. ``step`` is one RK4 step over the file's
``dt = 0.1`` s (rpg integrates with an implicit Gauss-Legendre method).

Quaternion norm: the exact flow keeps ``|q|`` constant (``dq/dt`` is a rotation of ``q``), and
RK4 shrinks it slowly (by ``~(|w| dt / 2)^6 / 144`` per step, below 1e-6 at the rate bounds).
The thrust direction is therefore written for ``q / |q|``: ``R(q) e_z`` in its homogeneous form
divided by ``|q|^2`` (rpg's ``1 - 2 q_x^2 - 2 q_y^2`` is ``q_w^2 - q_x^2 - q_y^2 + q_z^2`` for a
unit ``q``), so the drift never changes the thrust, and any non-zero ``q`` the sampler's box
draws is the attitude of ``q / |q|``.

Cost: rpg_mpc's default weights (``include/rpg_mpc/mpc_params.h``: position 200 (x, y) and 500
(z), attitude 50 on ``q - (1, 0, 0, 0)``, velocity 10, inputs 0.1 about the hover input ``(g, 0,
0, 0)``) divided by 200, so that the horizontal position error costs 1 per m^2::

    l = |p_xy - r_xy|^2 + 2.5 (p_z - r_z)^2 + 0.25 |q - (1, 0, 0, 0)|^2 + 0.05 |v|^2
        + 0.0481 (T - 1)^2 + 5e-4 |w|^2               (0.0481 = 5e-4 g^2, thrust in hover units)

The reference ``r_i`` is the target position (n_r = 3); rpg's terminal weight is its stage
weight, as here, where ``x_N`` enters the last stage cost.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from harness.ops import Ops
from harness.problems.base import ContinuousTimeProblem, Params, param


@dataclasses.dataclass(frozen=True)
class QuadrotorParams(Params):
    """The thrust bounds divide by ``g > 0``; thrust is never negative and its bounds do not cross."""

    ordered = (("thrust_min", "thrust_max"),)

    g: float = param(9.8066, ge=0.1, le=100)  # [m/s^2]
    dt: float = param(0.1, ge=1e-4, le=1)  # sampling period [s]
    thrust_min: float = param(2.0, ge=0, le=1e3)  # bounds of the mass-normalised thrust g T [m/s^2]
    thrust_max: float = param(20.0, ge=0.02, le=1e4)
    rate_xy_max: float = param(3.0, ge=1e-3, le=1e3)  # roll and pitch rate bound [rad/s]
    rate_z_max: float = param(1.0, ge=1e-3, le=1e3)  # yaw rate bound [rad/s]
    w_z: float = param(2.5, ge=0, le=2.5e3)  # relative to the horizontal position's (module docstring)
    w_q: float = param(0.25, ge=0, le=250)
    w_v: float = param(0.05, ge=0, le=50)
    w_T: float = param(5e-4 * 9.8066**2, ge=0, le=50)  # on (T - 1)^2: rpg's 0.1 / 200 on (g T - g)^2
    w_w: float = param(5e-4, ge=0, le=0.5)  # on |w|^2


class Quadrotor(ContinuousTimeProblem):
    name = "quadrotor"
    #: CasADi's eigen-reflect convexification does not converge on these Hessian blocks (its
    #: symmetric QR stalls on clustered eigenvalues, casadi/casadi#2973): sqpmethod runs without
    solver_options = {"sqpmethod": {"convexify_strategy": "none"}}
    n_x = 10
    n_u = 4
    n_r = 3
    state_names = ("p_x", "p_y", "p_z", "q_w", "q_x", "q_y", "q_z", "v_x", "v_y", "v_z")
    state_units = ("m", "m", "m", "", "", "", "", "m/s", "m/s", "m/s")
    control_names = ("T", "w_x", "w_y", "w_z")
    control_units = ("hover thrust", "rad/s", "rad/s", "rad/s")
    reference_names = ("p_x_ref", "p_y_ref", "p_z_ref")
    integrator = "rk4"
    substeps = 1
    N_max = 20
    sampler_file = "quadrotor.toml"
    closed_loop_reference = "sine:amplitude=1,period=5"
    source = (
        "uzh-rpg/rpg_mpc model/quadrotor_model_thrustrates.cpp and include/rpg_mpc/mpc_params.h "
        "(Falanga et al., PAMPC, IROS 2018)"
    )
    #: the default x0 box (as harness/samplers/quadrotor.toml): positions [m], q_w = 1 with small q_x,
    #: q_y, q_z (tilts up to ~20 deg; q is read as q/|q|), velocities [m/s]
    x0_low = np.array([-1.0, -1.0, -1.0, 1.0, -0.1, -0.1, -0.1, -1.0, -1.0, -1.0])
    x0_high = np.array([1.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 1.0, 1.0, 1.0])

    params_type = QuadrotorParams

    @property
    def u_max(self) -> np.ndarray:
        p = self.params
        return np.array([p.thrust_max / p.g, p.rate_xy_max, p.rate_xy_max, p.rate_z_max])

    @property
    def u_min(self) -> np.ndarray:
        p = self.params
        return np.array([p.thrust_min / p.g, -p.rate_xy_max, -p.rate_xy_max, -p.rate_z_max])

    #: hover thrust and zero rates: the input that holds a level attitude at rest
    hover_input = np.array([1.0, 0.0, 0.0, 0.0])

    def derivative(self, x: Any, u: Any, ops: Ops) -> Any:
        _, _, _, qw, qx, qy, qz, vx, vy, vz = ops.split(x)
        thrust, wx, wy, wz = ops.split(u)
        acc = self.params.g * thrust / (qw**2 + qx**2 + qy**2 + qz**2)  # attitude of q / |q|
        return ops.join(
            [
                vx,
                vy,
                vz,
                0.5 * (-wx * qx - wy * qy - wz * qz),
                0.5 * (wx * qw + wz * qy - wy * qz),
                0.5 * (wy * qw - wz * qx + wx * qz),
                0.5 * (wz * qw + wy * qx - wx * qy),
                2 * (qw * qy + qx * qz) * acc,
                2 * (qy * qz - qw * qx) * acc,
                (qw**2 - qx**2 - qy**2 + qz**2) * acc - self.params.g,
            ]
        )

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        p = self.params
        px, py, pz, qw, qx, qy, qz, vx, vy, vz = ops.split(x_next)
        rx, ry, rz = ops.split(r)
        thrust, wx, wy, wz = ops.split(u)
        return (
            (px - rx) ** 2
            + (py - ry) ** 2
            + p.w_z * (pz - rz) ** 2
            + p.w_q * ((qw - 1) ** 2 + qx**2 + qy**2 + qz**2)
            + p.w_v * (vx**2 + vy**2 + vz**2)
            + p.w_T * (thrust - 1) ** 2
            + p.w_w * (wx**2 + wy**2 + wz**2)
        )
