"""First-control sensitivities ``du0*/dx0`` of certified labels, by the implicit function theorem.

At a local optimum ``u*`` of the reduced N-step problem (:func:`~harness.solvers.certificate.reduced_problem`)
whose active set is strictly complementary (each control at a bound pushed there by a positive
multiplier, each path constraint at zero with a positive one) and whose KKT matrix is
nonsingular, the optimal controls are a differentiable function of ``x0``. Differentiating the
stationarity of the free controls and the active constraints gives::

    [W  J'] [du]     [M ]
    [J  0 ] [dl] = - [Jx] dx0

with ``W`` the Hessian of the Lagrangian ``V + lam' h_A`` in the free controls, ``M`` its mixed
derivative in ``x0``, ``J`` and ``Jx`` the active constraints' Jacobians; a control at a bound
does not move. The multipliers come from the point (least squares on the free controls'
stationarity), as the certificate recovers them, so no solver's own output is trusted; the
bounds count as active as the certificate counts them.

Where the point is degenerate (a weakly active bound or constraint, a singular KKT matrix) the
derivative does not exist: the answer is NaN and the label is left out of a Sobolev loss. A
test checks the sensitivities against central differences of re-solved labels.
"""

from __future__ import annotations

from typing import Any

import casadi
import numpy as np
from harness.solvers.certificate import ACTIVE, ACTIVE_H, TOLERANCES, primal_scale, reduced_problem

#: a multiplier (relative cost per full-range move of a control, per unit of a scaled constraint)
#: below this leaves its bound or constraint weakly active: no derivative there. Ten times the
#: certificate's stationarity tolerance, within which a multiplier's sign is not known
STRICT = 10 * TOLERANCES["stationarity"]
#: a KKT matrix this ill-conditioned counts as singular
MAX_CONDITION = 1e12


class Sensitivity:
    """``du0*/dx0 (n_u, n_x)`` of labels of one problem; CasADi functions built once per horizon."""

    def __init__(self, problem: Any) -> None:
        self.problem = problem
        self._fns: dict[int, tuple[casadi.Function, casadi.Function]] = {}

    def _functions(self, horizon: int) -> tuple[casadi.Function, casadi.Function]:
        if horizon not in self._fns:
            r = reduced_problem(self.problem, horizon)
            z = casadi.vec(r.u)  # step-major: u_0 first
            lam = casadi.SX.sym("lam", r.h.shape[0])
            lagrangian = r.cost + casadi.dot(lam, r.h)
            grad = casadi.gradient(lagrangian, z)
            first = casadi.Function(
                "first",
                [r.u, r.x0, r.ref],
                [
                    r.cost,
                    casadi.gradient(r.cost, z),
                    r.h,
                    casadi.jacobian(r.h, z),
                    casadi.jacobian(r.h, r.x0),
                ],
            )
            second = casadi.Function(
                "second", [r.u, r.x0, r.ref, lam], [casadi.jacobian(grad, z), casadi.jacobian(grad, r.x0)]
            )
            self._fns[horizon] = (first, second)
        return self._fns[horizon]

    def first_control(self, x0: np.ndarray, ref: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``du0*/dx0`` at the label ``u (N, n_u)`` from ``x0`` with ``ref (>= N, n_r)``; NaN where
        the point is degenerate or not finite."""
        pb = self.problem
        horizon, n_u, n_x = u.shape[0], pb.n_u, pb.n_x
        nan = np.full((n_u, n_x), np.nan)
        ref = np.asarray(ref)
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(x0)) and np.all(np.isfinite(ref[:horizon]))):
            return nan
        first, second = self._functions(horizon)
        args = (u.T, x0, np.asarray(ref)[:horizon].T)
        out = [np.array(a) for a in first(*args)]
        value, g, h, jac, jac_x = abs(out[0].item()), out[1].reshape(-1), out[2].reshape(-1), out[3], out[4]
        span = np.tile(np.where(np.isfinite(pb.u_max - pb.u_min), pb.u_max - pb.u_min, 1.0), horizon)
        scale = span / max(1.0, value)
        flat = u.reshape(-1)
        lower = flat - np.tile(pb.u_min, horizon) <= ACTIVE * span
        upper = np.tile(pb.u_max, horizon) - flat <= ACTIVE * span
        free = ~(lower | upper)
        h_scale = np.tile(primal_scale(pb.constraint_scale), horizon)
        active = np.flatnonzero(h / h_scale >= -ACTIVE_H) if h.size else np.zeros(0, dtype=int)
        lam = np.zeros(h.size)
        if active.size:
            a = jac[active][:, free].T  # (free, active)
            lam_a, *_ = np.linalg.lstsq(a, -g[free], rcond=None)
            if not np.all(lam_a * h_scale[active] / max(1.0, value) > STRICT):
                return nan  # weakly active (or the wrong sign: not a KKT point)
            lam[active] = lam_a
        # a bound's multiplier is the Lagrangian gradient pushing the control out of the box
        pushed = g + jac.T @ lam
        at_bound = np.where(lower, pushed, 0.0) + np.where(upper, -pushed, 0.0)
        if not np.all(at_bound[~free] * scale[~free] > STRICT):  # NaN fails too
            return nan
        w, m = (np.array(a) for a in second(*args, lam))
        nf = int(free.sum())
        kkt = np.zeros((nf + active.size, nf + active.size))
        kkt[:nf, :nf] = w[free][:, free]
        kkt[:nf, nf:] = jac[active][:, free].T
        kkt[nf:, :nf] = jac[active][:, free]
        rhs = -np.vstack([m[free], jac_x[active]])
        if not kkt.size:  # every control at a bound: none moves
            return np.zeros((n_u, n_x))
        if not np.isfinite(kkt).all() or np.linalg.cond(kkt) > MAX_CONDITION:
            return nan
        du = np.zeros((horizon * n_u, n_x))
        du[free] = np.linalg.solve(kkt, rhs)[:nf]
        return du[:n_u]
