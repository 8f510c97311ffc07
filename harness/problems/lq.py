"""Linear-quadratic tracking: the vehicle linearised at the origin.

Small angles and linear tires (``F = C (delta - slip)``) give ``x+ = A x + B u``
with the vehicle's own utility. Its N-step optimum has a closed form (the
condensed KKT system below), which makes it the harness's oracle: every solver
and every check must reproduce :meth:`LinearVehicle.optimal_controls`.
The control bound is wide so it never binds on the default sampling box.
"""

from __future__ import annotations

import dataclasses
from functools import cached_property
from typing import Any

import numpy as np

from harness.ops import Ops
from harness.problems.base import param
from harness.problems.condensing import prediction_matrices
from harness.problems.vehicle import Vehicle, VehicleParams


@dataclasses.dataclass(frozen=True)
class LQParams(VehicleParams):
    """The vehicle's parameters with a wide control bound, and ``w_u > 0``: the closed form
    solves ``H U = -g`` with ``H = Gamma' Q Gamma + w_u I``, positive definite for any w_u > 0
    (``Gamma' Q Gamma`` alone may be singular)."""

    u_max: float = param(10.0, ge=1e-3, le=1e4)
    w_u: float = param(10.0, ge=1e-3, le=1e4)


class LinearVehicle(Vehicle):
    """The vehicle with small angles and linear tires; everything but the dynamics is inherited."""

    name = "lq"
    source = "the vehicle linearised at the origin (small angles, linear tires); closed-form oracle"
    params_type = LQParams
    #: linear dynamics, quadratic cost, box bounds: a convex QP
    convex = True

    @cached_property
    def continuous_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """``dx/dt = A_c x + B_c u``: the linear bicycle model."""
        p = self.params
        cf, cr, vx = p.Cf, p.Cr, p.vx
        a_c = np.array(
            [
                [0.0, vx, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                [0.0, 0.0, -(cf + cr) / (p.mass * vx), (-cf * p.a + cr * p.b) / (p.mass * vx) - vx],
                [
                    0.0,
                    0.0,
                    (-cf * p.a + cr * p.b) / (p.Iz * vx),
                    -(cf * p.a**2 + cr * p.b**2) / (p.Iz * vx),
                ],
            ]
        )
        b_c = np.array([[0.0], [0.0], [cf / p.mass], [cf * p.a / p.Iz]])
        return a_c, b_c

    @cached_property
    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Discrete ``(A, B)`` of the inherited explicit Euler step."""
        a_c, b_c = self.continuous_matrices
        return np.eye(4) + self.dt * a_c, self.dt * b_c

    def derivative(self, x: Any, u: Any, ops: Ops) -> Any:
        a_c, b_c = self.continuous_matrices
        return ops.matvec(a_c, x) + ops.matvec(b_c, u)

    def optimal_controls(self, x0: np.ndarray, ref: np.ndarray, horizon: int) -> np.ndarray:
        """Exact N-step optimum ``u*_{0..N-1}``, batched: ``x0 (B, 4)``, ``ref (B, >=N, 1)``.

        Condensing ``X = Phi x0 + Gamma U`` turns the problem into the unconstrained
        quadratic ``U' H U + 2 U' g`` whose minimiser is ``U* = -H^-1 g``.
        """
        a, b = self.matrices
        p, n = self.params, horizon
        x0 = np.atleast_2d(np.asarray(x0, dtype=float))
        ref = np.asarray(ref, dtype=float).reshape(x0.shape[0], -1)[:, :n]
        phi, gamma = prediction_matrices(a, b, n)  # (4N, 4), (4N, N)
        q = np.diag([1.0, 0.0, 0.0, p.w_omega])
        q_bar = np.kron(np.eye(n), q)
        e_y = np.kron(np.eye(n), np.array([[1.0], [0.0], [0.0], [0.0]]))  # (4N, N)
        h = gamma.T @ q_bar @ gamma + p.w_u * np.eye(n)
        g = gamma.T @ (q_bar @ phi @ x0.T - e_y @ ref.T)  # (N, B)
        return -np.linalg.solve(h, g).T[..., None]  # (B, N, 1)
