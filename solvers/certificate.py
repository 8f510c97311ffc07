"""Optimality certificates: the harness's own verdict on a solution, whatever the solver said.

The N-step problem is ``min_u V(u) = sum_i l(x_i(u), r_i, u_{i-1})`` over the box
``u_min <= u <= u_max``, with ``x_i(u)`` the model rollout (the multiple-shooting NLP the
backends solve, with its dynamics eliminated). At a KKT point the dynamics multipliers are the
adjoints of the rollout, so the Lagrangian's gradient in ``u`` is the reduced gradient
``g = dV/du`` (one CasADi function per horizon, from the problem's single-source ``step`` and
``utility``), and the bound multipliers are recovered from it exactly: ``nu = max(g, 0)`` at a
lower bound, ``max(-g, 0)`` at an upper one (the solver's own multipliers are not needed, so
every backend is judged alike). From the returned point:

- ``primal_infeasibility``: how far the solver's raw iterate left the bounds, or its states
  left the rollout of its controls (0 for a feasible point);
- ``stationarity``: the largest projected-gradient component, scaled to be dimensionless:
  ``|g_i| (u_max - u_min)_i / max(1, V)``, the relative cost a full-range move of control i
  would gain to first order (a component counts as at its bound within ``ACTIVE`` of the range,
  and only with the multiplier's sign that the bound allows);
- ``complementarity``: the largest ``nu_i * distance to its bound``, scaled the same way.

Verdicts: ``optimal`` (every residual within its tolerance, whatever the status said),
``uncertified`` (the solver said success, the residuals disagree), ``infeasible`` (the solver
reported an infeasible problem and the point is not certified) and ``solver_failed`` (anything
else). Tolerances: :data:`TOLERANCES` (documented in the README; the solvers themselves run
to 1e-9..1e-10).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import casadi
import numpy as np

from solvers.buffered import Buffered

VERDICTS = ("optimal", "uncertified", "infeasible", "solver_failed")
#: residual -> largest value a certified optimum may have
TOLERANCES = {"primal_infeasibility": 1e-7, "stationarity": 1e-6, "complementarity": 1e-6}
#: a control within this share of its range from a bound counts as at the bound
ACTIVE = 1e-7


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


class Certifier:
    """Certificates for one problem; the reduced-gradient function is built once per horizon."""

    def __init__(self, problem: Any) -> None:
        self.problem = problem
        self._grads: dict[int, Buffered] = {}

    def _grad(self, horizon: int) -> Buffered:
        if horizon not in self._grads:
            pb = self.problem
            u = casadi.SX.sym("u", pb.n_u, horizon)
            x0 = casadi.SX.sym("x0", pb.n_x)
            ref = casadi.SX.sym("r", pb.n_r, horizon)
            x, cost = x0, 0
            for k in range(horizon):
                x = pb.casadi_step(x, u[:, k])
                cost += pb.casadi_utility(x, ref[:, k], u[:, k])
            fn = casadi.Function("dV", [u, x0, ref], [cost, casadi.gradient(cost, u)])
            self._grads[horizon] = Buffered(fn)
        return self._grads[horizon]

    def residuals(
        self, x0: np.ndarray, ref: np.ndarray, u: np.ndarray, raw_excess: float = 0.0, defect: float = 0.0
    ) -> dict[str, float]:
        """Residuals of the controls ``u (N, n_u)`` (inside the bounds) from ``x0`` with ``ref``.

        ``raw_excess`` and ``defect`` are how far the solver's own iterate left the bounds and
        the rollout before the harness clipped and re-rolled it.
        """
        pb = self.problem
        horizon = u.shape[0]
        out, grad = self._grad(horizon)(u, x0, np.asarray(ref)[:horizon])
        value = float(out.item())
        g = np.reshape(grad, u.shape)  # (N, n_u): Buffered takes and gives the transposed layout
        if not (np.isfinite(value) and np.all(np.isfinite(g))):  # an overflowing cost proves nothing
            return dict.fromkeys(TOLERANCES, float("nan"))
        span = pb.u_max - pb.u_min
        scale = span / max(1.0, abs(value))
        at_lower = u - pb.u_min <= ACTIVE * span
        at_upper = pb.u_max - u <= ACTIVE * span
        # projected gradient: at a bound only the direction that leaves the box is allowed
        projected = np.where(at_lower, np.minimum(g, 0.0), np.where(at_upper, np.maximum(g, 0.0), g))
        nu = np.where(at_lower, np.maximum(g, 0.0), 0.0) + np.where(at_upper, np.maximum(-g, 0.0), 0.0)
        distance = np.where(at_lower, u - pb.u_min, 0.0) + np.where(at_upper, pb.u_max - u, 0.0)
        return {
            "primal_infeasibility": float(max(raw_excess, defect)),
            "stationarity": float(np.max(np.abs(projected) * scale)),
            "complementarity": float(np.max(nu * np.abs(distance) * scale / span)),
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
    ) -> Certificate:
        if not np.all(np.isfinite(u)):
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
            x0, ref, sol.u, sol.success, sol.status, sol.bound_violation, sol.defect
        )
        return dataclasses.replace(sol, certificate=cert)


#: a multistart optimum this much (relative) below the solution's cost flags it as not global
MULTISTART_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class Multistart:
    """The global-optimality probe of one solution: the best of ``starts`` random feasible starts."""

    starts: int
    best_cost: float
    gap: float  # (cost - best) / max(1, |best|); > MULTISTART_TOL flags the solution
    flagged: bool


def multistart(
    solver: Any, sol: Any, x0: np.ndarray, ref: np.ndarray, starts: int, seed: int = 0
) -> Multistart:
    """Re-solve from ``starts`` random controls in the box (each rolled out: a feasible start).

    Only certified optima among the re-solves count. The vehicle with Fiala tyres is nonconvex,
    so a certified (local) optimum can still be beaten: this says whether one was found.
    """
    pb = solver.certifier.problem if hasattr(solver, "certifier") else solver.problem
    rng = np.random.default_rng(seed)
    costs = [sol.cost] if sol.certified else []
    for _ in range(starts):
        guess = rng.uniform(pb.u_min, pb.u_max, size=sol.u.shape)
        warm = dataclasses.replace(sol, u=guess, success=False, status="guess", certificate=None)
        other = solver.solve(x0, ref, sol.horizon, warm)
        if other.certified and np.isfinite(other.cost):
            costs.append(other.cost)
    best = min(costs) if costs else float("nan")
    gap = (sol.cost - best) / max(1.0, abs(best)) if costs else float("nan")
    return Multistart(starts, float(best), float(gap), bool(not np.isfinite(gap) or gap > MULTISTART_TOL))
