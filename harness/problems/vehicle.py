"""The paper's example: vehicle lateral path tracking with Fiala tires.

State ``x = [y, phi, v_y, omega]``, control ``u = delta`` (front wheel angle),
explicit Euler at ``1/dt`` Hz. Cornering stiffnesses are positive and the tire
force is ``F = -C tan(alpha) (...)``, which is the paper's ``k = -C`` written in
the ``F = k alpha`` convention: positive steering gives positive lateral force.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from harness.ops import Ops
from harness.problems.base import ContinuousTimeProblem, Params, param


@dataclasses.dataclass(frozen=True)
class VehicleParams(Params):
    """Slip angles divide by ``vx`` and the Fiala force by ``mu m g`` and the stiffnesses, the
    axle loads by ``a + b``: those are all > 0, like the sampling period and the steering bound;
    the dynamic bicycle model means nothing below walking pace (``vx >= 1 m/s``)."""

    vx: float = param(16.0, ge=1, le=100)  # longitudinal speed [m/s]
    mass: float = param(1500.0, ge=1, le=1e6)  # [kg]
    a: float = param(1.14, ge=0.01, le=10)  # CG to front axle [m]
    b: float = param(1.40, ge=0.01, le=10)  # CG to rear axle [m]
    Iz: float = param(2420.0, ge=1, le=1e7)  # yaw inertia [kg m^2]
    mu: float = param(1.0, ge=0.01, le=2)  # tire-road friction
    g: float = param(9.81, ge=0.1, le=100)  # [m/s^2]
    Cf: float = param(88000.0, ge=10, le=1e8)  # front cornering stiffness [N/rad]
    Cr: float = param(94000.0, ge=10, le=1e8)  # rear cornering stiffness [N/rad]
    dt: float = param(0.05, ge=1e-4, le=1)  # sampling period [s] (20 Hz)
    u_max: float = param(0.2, ge=1e-3, le=1)  # steering bound [rad]
    w_u: float = param(10.0, ge=0, le=1e4)  # control weight in the utility
    w_omega: float = param(1.0, ge=0, le=1e3)  # yaw-rate weight in the utility


def tracking_utility(p: VehicleParams, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
    """``l = (y_i - r_i)^2 + w_u u_{i-1}^2 + w_omega omega_i^2`` (the paper's utility)."""
    y, _, _, omega = ops.split(x_next)
    (ref,) = ops.split(r)
    (delta,) = ops.split(u)
    return (y - ref) ** 2 + p.w_u * delta**2 + p.w_omega * omega**2


def fiala_force(alpha: Any, stiffness: float, mu_fz: float, ops: Ops) -> Any:
    """Fiala lateral force; saturates at ``mu Fz`` beyond the sliding slip angle."""
    t = ops.tan(alpha)
    linear_region = (
        -stiffness * t * (stiffness**2 * t**2 / (27 * mu_fz**2) - stiffness * ops.abs(t) / (3 * mu_fz) + 1)
    )
    alpha_slide = np.arctan(3 * mu_fz / stiffness)
    return ops.where(ops.abs(alpha) <= alpha_slide, linear_region, -mu_fz * ops.sign(alpha))


class Vehicle(ContinuousTimeProblem):
    name = "vehicle"
    n_x = 4
    n_u = 1
    state_names = ("y", "phi", "v_y", "omega")
    state_units = ("m", "rad", "m/s", "rad/s")
    control_names = ("delta",)
    control_units = ("rad",)
    reference_names = ("y_ref",)
    integrator = "euler"
    plant_perturbation = {"mass": 1650.0, "mu": 0.8}  # the paper's HIL gap: heavier, less grip
    source = "Recurrent Model Predictive Control (RMPC paper), the vehicle of its HIL experiment"
    x0_low = np.array([-1.5, -0.15, -0.5, -0.3])
    x0_high = np.array([1.5, 0.15, 0.5, 0.3])

    params_type = VehicleParams

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.params.u_max])

    def tire_forces(self, x: Any, u: Any, ops: Ops) -> tuple[Any, Any]:
        """Front and rear lateral forces ``(F_yf, F_yr)``."""
        p = self.params
        _, _, vy, omega = ops.split(x)
        (delta,) = ops.split(u)
        fz_f = p.b / (p.a + p.b) * p.mass * p.g
        fz_r = p.a / (p.a + p.b) * p.mass * p.g
        alpha_f = ops.atan((vy + p.a * omega) / p.vx) - delta
        alpha_r = ops.atan((vy - p.b * omega) / p.vx)
        return (
            fiala_force(alpha_f, p.Cf, p.mu * fz_f, ops),
            fiala_force(alpha_r, p.Cr, p.mu * fz_r, ops),
        )

    def derivative(self, x: Any, u: Any, ops: Ops) -> Any:
        """Continuous-time ``dx/dt``: one explicit Euler step per period makes ``step`` (the
        paper's model); the finer plant integrates it with RK4."""
        p = self.params
        _, phi, vy, omega = ops.split(x)
        (delta,) = ops.split(u)
        f_yf, f_yr = self.tire_forces(x, u, ops)
        return ops.join(
            [
                p.vx * ops.sin(phi) + vy * ops.cos(phi),
                omega,
                (f_yf * ops.cos(delta) + f_yr) / p.mass - p.vx * omega,
                (p.a * f_yf * ops.cos(delta) - p.b * f_yr) / p.Iz,
            ]
        )

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        return tracking_utility(self.params, x_next, r, u, ops)
