"""Optimality certificates: the harness's own verdict on a solution, whatever the solver said.

The N-step problem is ``min_u V(u) = sum_i l(x_i(u), r_i, u_{i-1}) + V_f(x_N, r_N)`` over the
box ``u_min <= u <= u_max`` and the path constraints ``h(x_i(u), u_{i-1}) <= 0``, with
``x_i(u)`` the model rollout (the multiple-shooting NLP the backends solve, with its dynamics
eliminated). At a KKT point the dynamics multipliers are the adjoints of the rollout, so the
Lagrangian's gradient in ``u`` is ``g + J' lambda + nu`` with the reduced gradient ``g = dV/du``
and the path constraints' Jacobian ``J = dh/du`` (one CasADi function per horizon, from the
problem's single-source ``step``, ``utility``, ``terminal_cost`` and ``constraints``). The
multipliers of the active bounds and constraints are recovered from the point by nonnegative
least squares (``scipy.optimize.nnls``; without active path constraints it has the closed
form ``nu = max(g, 0)`` at a lower bound, ``max(-g, 0)`` at an upper one), so the solver's own
multipliers are not needed and every backend is judged alike. In control units scaled by the
range (``z = u / (u_max - u_min)``) and the cost by ``max(1, V)``, from the returned point:

- ``primal_infeasibility``: how far the solver's raw iterate left the bounds, its states left
  the rollout of its controls, or the rollout broke a path constraint (0 for a feasible point),
  each on its own scale (:func:`primal_scale`: ``max(1, |value|)``, as ipopt and fatrop scale
  their own bound relaxation): a bound's overshoot over ``max(1, |bound|)``, a state's defect
  over ``max(1, |x|)`` of the rollout, ``h_j`` over ``max(1, |Problem.constraint_scale[j]|)``.
  So 8e-7 N beyond a bound of 80 N is 1e-8 (certified) and 8e-7 beyond a bound of 1 or 0.01
  is 8e-7 (not): the tolerance is relative above 1, absolute below;
- ``stationarity``: the largest component of the scaled Lagrangian gradient, the relative cost
  a full-range move of control i would gain to first order (a bound counts as active within
  ``ACTIVE`` of the range, a path constraint within ``ACTIVE_H`` of zero on its scale;
  multipliers have the sign the constraint allows);
- ``complementarity``: the largest multiplier times its constraint's distance from zero.

A point with any value that is not a finite number (its controls, the solver's states, cost,
bound excursion or defect, the rollout, the cost's gradient, ``h`` or its Jacobian) has NaN
residuals, so it is never certified: NaN compares false with every tolerance.

Verdicts: ``optimal`` (every residual within its tolerance, whatever the status said),
``uncertified`` (the solver said success, the residuals disagree), ``infeasible`` (the solver
reported an infeasible problem and the point is not certified) and ``solver_failed`` (anything
else). Tolerances: :data:`TOLERANCES` (documented in the README; the solvers themselves run
to 1e-9..1e-10).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import casadi
import numpy as np
from harness.solvers.buffered import Buffered
from scipy.optimize import nnls

VERDICTS = ("optimal", "uncertified", "infeasible", "solver_failed")
#: residual -> largest value a certified optimum may have (primal infeasibility on each
#: quantity's :func:`primal_scale`)
TOLERANCES = {"primal_infeasibility": 1e-7, "stationarity": 1e-6, "complementarity": 1e-6}
#: a control within this share of its range from a bound counts as at the bound, and a path
#: constraint with ``h >= -ACTIVE_H`` (on its scale) as active. Wide on purpose: an interior-point
#: solver stops ``mu / multiplier`` short of a weakly active bound (1.7e-6 on the double integrator
#: at ipopt's tol 1e-10); the complementarity residual (multiplier x distance) is what must be small.
ACTIVE = 1e-5
ACTIVE_H = 1e-5


def primal_scale(value: Any) -> np.ndarray:
    """The scale a primal excursion from ``value`` is judged on: ``max(1, |value|)`` per component."""
    return np.maximum(1.0, np.abs(value))


def relative_excess(raw: np.ndarray, kept: np.ndarray) -> float:
    """How far a solver's raw iterate left what the harness keeps of it (the bounds it is clipped
    into, the rollout of its controls): the largest ``|raw - kept|`` over ``primal_scale(kept)``,
    NaN when either is. Every backend reports its excursions through this one definition."""
    return float(np.max(np.abs(np.asarray(raw) - kept) / primal_scale(kept), initial=0.0))


@dataclasses.dataclass(frozen=True)
class Certificate:
    """The residuals of one solution and the verdict they give."""

    primal_infeasibility: float
    stationarity: float
    complementarity: float
    verdict: str

    @property
    def certified(self) -> bool:
        return self.verdict == "optimal"

    def residuals(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in TOLERANCES}


def verdict(residuals: dict[str, float], solver_success: bool, status: str) -> str:
    """The taxonomy: certified residuals win; otherwise the solver's word decides the kind of failure."""
    if all(np.isfinite(residuals[k]) and residuals[k] <= tol for k, tol in TOLERANCES.items()):
        return "optimal"
    if solver_success:
        return "uncertified"
    return "infeasible" if "infeasib" in status.lower() else "solver_failed"


class Reduced(NamedTuple):
    """The N-step problem with its dynamics eliminated, symbolic (CasADi SX): controls ``u (n_u, N)``,
    ``x0``, references ``ref (n_r, N)``; the cost ``V``, ``h`` stacked by step, the states ``x_1..x_N``."""

    u: casadi.SX
    x0: casadi.SX
    ref: casadi.SX
    cost: casadi.SX
    h: casadi.SX
    states: casadi.SX


def reduced_problem(problem: Any, horizon: int) -> Reduced:
    """:class:`Reduced` of ``problem`` at ``horizon``, from its single-source step, utility,
    terminal cost and constraints: what the certificate and the sensitivities judge a label on."""
    pb = problem
    u = casadi.SX.sym("u", pb.n_u, horizon)
    x0 = casadi.SX.sym("x0", pb.n_x)
    ref = casadi.SX.sym("r", pb.n_r, horizon)
    x, cost, h, states = x0, 0, [], []
    for k in range(horizon):
        x = pb.casadi_step(x, u[:, k])
        states.append(x)
        cost += pb.casadi_utility(x, ref[:, k], u[:, k])
        h.append(pb.casadi_constraints(x, u[:, k]))
    cost += pb.casadi_terminal(x, ref[:, horizon - 1])
    return Reduced(u, x0, ref, cost, casadi.vertcat(*h), casadi.vertcat(*states))


class Certifier:
    """Certificates for one problem; the reduced-gradient function is built once per horizon."""

    def __init__(self, problem: Any) -> None:
        self.problem = problem
        self._grads: dict[int, Buffered] = {}

    def _grad(self, horizon: int) -> Buffered:
        """``(V, dV/du, h, dh/du, x_1..x_N)`` of the controls; ``h`` stacks ``h(x_i, u_{i-1})`` by step."""
        if horizon not in self._grads:
            r = reduced_problem(self.problem, horizon)
            jac = casadi.densify(casadi.jacobian(r.h, casadi.vec(r.u)))
            outputs = [r.cost, casadi.gradient(r.cost, r.u), r.h, jac.T, r.states]
            self._grads[horizon] = Buffered(casadi.Function("dV", [r.u, r.x0, r.ref], outputs))
        return self._grads[horizon]

    def residuals(
        self, x0: np.ndarray, ref: np.ndarray, u: np.ndarray, raw_excess: float = 0.0, defect: float = 0.0
    ) -> dict[str, float]:
        """Residuals of the controls ``u (N, n_u)`` (inside the bounds) from ``x0`` with ``ref``.

        ``raw_excess`` and ``defect`` are how far the solver's own iterate left the bounds and
        the rollout before the harness clipped and re-rolled it, already relative
        (:func:`relative_excess`); ``h`` is judged here over its :func:`primal_scale`.
        """
        pb = self.problem
        horizon = u.shape[0]
        out, grad, h, jac_t, states = self._grad(horizon)(u, x0, np.asarray(ref)[:horizon])
        value = float(out.item())
        g = np.reshape(grad, u.shape)  # (N, n_u): Buffered takes and gives the transposed layout
        if not all(np.all(np.isfinite(a)) for a in (value, g, h, jac_t, states, raw_excess, defect)):
            # an overflowing cost or a rollout that left the numbers proves nothing
            return dict.fromkeys(TOLERANCES, float("nan"))
        u_min, u_max = pb.u_min, pb.u_max  # properties: each read builds its arrays again
        span = u_max - u_min
        span = np.where(np.isfinite(span), span, 1.0)  # an unbounded input: judged in its own unit
        scale = span / max(1.0, abs(value))
        above, below = u - u_min, u_max - u
        at_lower = above <= ACTIVE * span
        at_upper = below <= ACTIVE * span
        distance = np.where(at_lower, above, 0.0) + np.where(at_upper, below, 0.0)
        h_scale = np.tile(primal_scale(pb.constraint_scale), horizon)  # h is stacked by step
        h = np.reshape(h, -1) / h_scale
        infeasible = float(np.max([raw_excess, defect, np.max(h, initial=0.0)]))
        active_h = np.flatnonzero(h >= -ACTIVE_H)
        if not active_h.size:  # box only: the multipliers in closed form
            projected = np.where(at_lower, np.minimum(g, 0.0), np.where(at_upper, np.maximum(g, 0.0), g))
            nu = np.where(at_lower, np.maximum(g, 0.0), 0.0) + np.where(at_upper, np.maximum(-g, 0.0), 0.0)
            return {
                "primal_infeasibility": infeasible,
                "stationarity": float(np.max(np.abs(projected) * scale)),
                "complementarity": float(np.max(nu * np.abs(distance) * scale / span)),
            }
        # scaled gradient of V and of every active constraint in z = u / span (flat, step-major)
        gs = (g * scale).reshape(-1)
        box = np.flatnonzero(at_lower.reshape(-1) | at_upper.reshape(-1))
        sign = np.where(at_lower.reshape(-1)[box], -1.0, 1.0)  # d(u_min - u)/du = -1, d(u - u_max)/du = 1
        columns = np.zeros((gs.size, box.size))
        columns[box, np.arange(box.size)] = sign
        # d(h / its scale)/dz; its multipliers are in relative cost per unit of the scaled h
        path = np.reshape(jac_t, (-1, gs.size)).T[:, active_h] * np.tile(span, horizon)[:, None]
        path /= h_scale[active_h]
        a = np.hstack([columns, path])
        lam, _ = nnls(a, -gs)
        stationarity = float(np.max(np.abs(gs + a @ lam)))
        gaps = np.concatenate([(distance / span).reshape(-1)[box], np.abs(h[active_h])])
        return {
            "primal_infeasibility": infeasible,
            "stationarity": stationarity,
            "complementarity": float(np.max(lam * gaps)),
        }

    def certify(
        self,
        x0: np.ndarray,
        ref: np.ndarray,
        u: np.ndarray,
        solver_success: bool,
        status: str,
        raw_excess: float = 0.0,
        defect: float = 0.0,
        x: np.ndarray | None = None,
        cost: float | None = None,
    ) -> Certificate:
        """The certificate of ``u``; ``x`` and ``cost`` are the solution's own states and cost
        (when given): a NaN or infinite value anywhere (controls, states, cost, residuals) is
        never certified, whichever the residuals would say of the rest."""
        given = [u, *(a for a in (x, cost) if a is not None)]
        if not all(np.all(np.isfinite(a)) for a in given):
            nan = float("nan")
            return Certificate(nan, nan, nan, verdict({k: nan for k in TOLERANCES}, solver_success, status))
        res = self.residuals(x0, ref, u, raw_excess, defect)
        return Certificate(**res, verdict=verdict(res, solver_success, status))


class CertifiedSolver:
    """Any solver, with the harness's certificate attached to every solution it returns."""

    def __init__(self, solver: Any, problem: Any) -> None:
        self.solver = solver
        self.name = solver.name
        self.certifier = Certifier(problem)

    def __getattr__(self, name: str) -> Any:  # options, exact, the backend's own helpers
        if name in ("solver", "certifier"):  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.solver, name)

    def solve(self, x0: np.ndarray, ref: np.ndarray, horizon: int, warm: Any = None) -> Any:
        sol = self.solver.solve(x0, ref, horizon, warm)
        x0, ref = self.certifier.problem.check_point(x0, ref, horizon)
        cert = self.certifier.certify(
            x0, ref, sol.u, sol.success, sol.status, sol.bound_violation, sol.defect, sol.x, sol.cost
        )
        return dataclasses.replace(sol, certificate=cert)

