"""A state-constrained double integrator, and its convex-QP oracle.

``p+ = p + dt v + dt^2/2 u``, ``v+ = v + dt u`` (the exact zero-order-hold discretisation),
``|u| <= 1``, path constraint ``|v_i| <= 1``, stage cost ``(p_i - r_i)^2 + 0.1 v_i^2 +
0.01 u_{i-1}^2``. The N-step problem is a strictly convex QP, so
:meth:`DoubleIntegrator.optimal_controls` solves it exactly with an active-set QP solver
(qpOASES through CasADi's ``conic``) from matrices written here by hand, independently of
``step`` and ``utility``: the harness's second analytic-grade oracle, the first with
active state constraints.
"""

from __future__ import annotations

import dataclasses
from functools import cache
from typing import Any

import casadi
import numpy as np

from harness.ops import Ops
from harness.problems.base import Params, Problem, ProblemError, param
from harness.problems.condensing import prediction_matrices


@dataclasses.dataclass(frozen=True)
class DoubleIntegratorParams(Params):
    """``w_u > 0`` keeps the QP oracle strictly convex; ``v_max > 0`` leaves a feasible set."""

    dt: float = param(0.1, ge=1e-4, le=1)  # [s]
    u_max: float = param(1.0, ge=1e-3, le=1e3)  # |u| <= u_max [m/s^2]
    v_max: float = param(1.0, ge=1e-3, le=1e3)  # |v_i| <= v_max [m/s]
    w_v: float = param(0.1, ge=0, le=100)
    w_u: float = param(0.01, ge=1e-5, le=10)


class DoubleIntegrator(Problem):
    name = "double_integrator"
    #: a strictly convex QP (linear dynamics and constraints, quadratic cost)
    convex = True
    n_x = 2
    n_u = 1
    state_names = ("p", "v")
    state_units = ("m", "m/s")
    control_names = ("a",)
    control_units = ("m/s^2",)
    reference_names = ("p_ref",)
    constraint_names = ("v <= v_max", "v >= -v_max")
    x0_low = np.array([-3.0, -1.0])
    x0_high = np.array([3.0, 1.0])
    ref_low = -3.0
    ref_high = 3.0
    sampler_file = "double_integrator.toml"
    #: peak speed 2 * 2 pi / 8 = 1.57 > v_max: the velocity limit binds in closed loop too
    closed_loop_reference = "sine:amplitude=2,period=8"
    source = "textbook double integrator with a velocity limit (exact ZOH discretisation)"

    params_type = DoubleIntegratorParams

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.params.u_max])

    def step(self, x: Any, u: Any, ops: Ops) -> Any:
        p, v = ops.split(x)
        (a,) = ops.split(u)
        dt = self.dt
        return ops.join([p + dt * v + 0.5 * dt**2 * a, v + dt * a])

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        p, v = ops.split(x_next)
        (ref,) = ops.split(r)
        (a,) = ops.split(u)
        return (p - ref) ** 2 + self.params.w_v * v**2 + self.params.w_u * a**2

    def constraints(self, x_next: Any, u: Any, ops: Ops) -> Any:
        _, v = ops.split(x_next)
        return ops.join([v - self.params.v_max, -v - self.params.v_max])

    @property
    def constraint_scale(self) -> np.ndarray:
        """Both sides compare a speed with ``v_max``."""
        return np.full(2, self.params.v_max)

    def terminal_set(self, x: Any, ops: Ops) -> Any:
        """``|v| <= v_max``, the constraint set itself: braking (:meth:`backup`) never speeds up."""
        _, v = ops.split(x)
        return ops.join([v - self.params.v_max, -v - self.params.v_max])

    def backup(self, x: Any, ops: Ops) -> Any:
        """Brake: ``a = clip(-v / dt, -u_max, u_max)``, so ``|v+| <= |v|`` within the control bound."""
        _, v = ops.split(x)
        a, limit = -v / self.dt, self.params.u_max
        return ops.join([ops.where(a > limit, limit, ops.where(a < -limit, -limit, a))])

    # -- the oracle ------------------------------------------------------------------------
    def qp(self, horizon: int) -> dict[str, np.ndarray]:
        """The condensed QP ``min U'HU/2 + (G z)'U`` s.t. ``lba <= A U + E z <= uba``, box on U,
        with ``z = [x0; r_1..r_N]``: the predictions ``X = Phi x0 + Gamma U`` by hand."""
        p, n = self.params, horizon
        a = np.array([[1.0, p.dt], [0.0, 1.0]])
        b = np.array([[0.5 * p.dt**2], [p.dt]])
        phi, gamma = prediction_matrices(a, b, n)  # (2N, 2), (2N, N)
        q_bar = np.kron(np.eye(n), np.diag([1.0, p.w_v]))
        e_p = np.kron(np.eye(n), np.array([[1.0], [0.0]]))  # (2N, N): p_i - r_i
        # cost = (Phi x0 + Gamma U)' Q (.) - 2 r' E_p' (.) + r'r + w_u U'U
        h = 2 * (gamma.T @ q_bar @ gamma + p.w_u * np.eye(n))
        g = 2 * np.hstack([gamma.T @ q_bar @ phi, -gamma.T @ e_p])  # (N, 2 + N)
        sel_v = np.kron(np.eye(n), np.array([[0.0, 1.0]]))  # v_i rows
        return {"H": h, "G": g, "A": sel_v @ gamma, "E": np.hstack([sel_v @ phi, np.zeros((n, n))])}

    def optimal_controls(self, x0: np.ndarray, ref: np.ndarray, horizon: int) -> np.ndarray:
        """Exact N-step optimum ``u*_{0..N-1}``, batched: ``x0 (B, 2)``, ``ref (B, >=N, 1)``."""
        x0 = np.atleast_2d(np.asarray(x0, dtype=float))
        ref = np.asarray(ref, dtype=float).reshape(x0.shape[0], -1)[:, :horizon]
        if ref.shape[1] < horizon:
            raise ProblemError(f"horizon {horizon} needs {horizon} references, got {ref.shape[1]}")
        from harness.silence import captured_stdout  # qpOASES prints its banner on first use

        m = self.qp(horizon)
        with captured_stdout():
            solver = _qpoases(horizon, m["H"].shape[0])
        p = self.params
        out = []
        for z in np.hstack([x0, ref]):
            offset = m["E"] @ z
            with captured_stdout():
                sol = solver(
                    h=m["H"],
                    g=m["G"] @ z,
                    a=m["A"],
                    lba=-p.v_max - offset,
                    uba=p.v_max - offset,
                    lbx=-p.u_max,
                    ubx=p.u_max,
                )
            if not solver.stats()["success"]:
                raise ProblemError(f"the QP oracle failed ({solver.stats()['return_status']}) at z = {z}")
            out.append(np.asarray(sol["x"]).reshape(-1))
        return np.asarray(out)[..., None]


@cache
def _qpoases(horizon: int, n: int) -> casadi.Function:
    """An active-set QP solver for the dense ``n``-variable, ``horizon``-row problem."""
    return casadi.conic(
        f"di_qp_{horizon}",
        "qpoases",
        {"h": casadi.Sparsity.dense(n, n), "a": casadi.Sparsity.dense(horizon, n)},
        {"printLevel": "none", "error_on_fail": False},
    )
