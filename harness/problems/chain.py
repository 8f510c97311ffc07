"""acados' chain of masses, with the number of masses a parameter (timing against ``n_x``).

The model of ``examples/acados_python/chain_mass/export_chain_mass_model.py`` in the acados
repository (after Kouzoupis et al. 2018, "Recent Advances in Quadratic Programming Algorithms for
Nonlinear Model Predictive Control"): ``n`` balls of mass ``m`` joined by ``n - 1`` springs
(constant ``D``, rest length ``L``). The first ball is fixed at the origin, the last one is
moved by its velocity ``u`` (``|u_j| <= 1`` m/s), and the ``M = n - 2`` balls in between feel
the springs and gravity::

    x = [p_1, .., p_{M+1}, v_1, .., v_M]      (n_x = 6 n - 9; p_{M+1} is the controlled end)
    dp_j/dt = v_j,  dp_{M+1}/dt = u,
    dv_j/dt = (F_j - F_{j-1}) - g e_z,  F_j = D/m (1 - L/|p_{j+1} - p_j|)(p_{j+1} - p_j)

(``p_0 = 0``; ``F_j`` is the spring acceleration of link ``j``, as in the acados model). ``step`` is
two RK4 steps over ``dt = 0.2`` s, the ERK4 discretisation of the acados example
``solution_sensitivity_example.py``. Parameters: ``get_chain_params`` of ``utils.py``.

Cost (``main.py``): ``(x - x_rest)' Q (x - x_rest) + 0.01 |u|^2`` with ``Q = I`` except the
end's position, weighted ``M + 1``; acados writes it ``0.5 |y - y_ref|^2_W`` with ``W = 2
diag(Q, 0.01 I)``. acados sums it over ``(x_k, u_k)``, k < N, plus ``x_N``'s terminal term with
the same ``Q``; the harness pairs ``x_{k+1}`` with ``u_k`` for k < N, the same sum but for the
constant ``x_0`` term, so there is no separate terminal cost. ``x_rest`` is the hanging
steady state with the end at ``(stretch L (n - 1), 0, 0)`` (``compute_steady_state``).

Reference (one per step): the angle ``psi`` [rad] of the chain's vertical plane about the
vertical axis through the fixed ball; the target is ``x_rest`` turned by ``psi`` about that
axis. Gravity and the springs are invariant under that turn, so every target is a steady
state of the model, and ``psi = 0`` is the example's own target. Not modelled: the example's
soft wall constraint (the harness's path constraints are hard) and its plant disturbances.
"""

from __future__ import annotations

import dataclasses
from functools import cached_property
from typing import Any

import casadi
import numpy as np

from harness.ops import Ops, casadi_ops
from harness.problems.base import ContinuousTimeProblem, Params, ProblemError, param

#: the most masses a chain may have: n_x = 111, where an N = 20 ipopt solve takes 1.7 GB
MAX_MASSES = 20


@dataclasses.dataclass(frozen=True)
class ChainParams(Params):
    """``masses`` is a size, capped at :data:`MAX_MASSES` so that no spec can ask for unbounded
    memory. The springs divide by ``m`` and by their length, which ``L > 0`` and ``stretch > 0``
    keep away from zero at rest."""

    masses: float = param(3.0, ge=3, le=MAX_MASSES, integer=True)  # n, the fixed ball and the end included
    m: float = param(0.033, ge=1e-5, le=100)  # mass of each ball [kg]
    D: float = param(1.0, ge=1e-3, le=1e3)  # spring constant [N/m]
    L: float = param(0.033, ge=1e-5, le=100)  # rest length of each spring [m]
    g: float = param(9.81, ge=0, le=100)  # [m/s^2]
    stretch: float = param(6.0, ge=1e-3, le=1e3)  # the end's target is at x = stretch * L * (n - 1)
    dt: float = param(0.2, ge=1e-4, le=1)  # sampling period [s]
    u_max: float = param(1.0, ge=1e-3, le=1e3)  # |u_j| <= u_max [m/s]
    w_u: float = param(0.01, ge=0, le=10)  # control weight


#: half-width of the default x0 box around the rest state: positions [m] (links stay longer
#: than 0.19 m apart, so no spring comes near zero length) and velocities [m/s]
X0_POSITION = 0.05
X0_VELOCITY = 0.5


class Chain(ContinuousTimeProblem):
    name = "chain"
    #: CasADi's eigen-reflect convexification does not converge on these Hessian blocks (its
    #: symmetric QR stalls on clustered eigenvalues, casadi/casadi#2973): sqpmethod runs without
    solver_options = {"sqpmethod": {"convexify_strategy": "none"}}
    n_u = 3
    control_names = ("u_x", "u_y", "u_z")
    control_units = ("m/s", "m/s", "m/s")
    reference_names = ("psi_ref",)
    integrator = "rk4"
    substeps = 2
    N_max = 20
    sampler_file = "chain.toml"
    closed_loop_reference = "constant:value=0.3"
    ref_low = -0.5
    ref_high = 0.5
    source = (
        "acados examples/acados_python/chain_mass (export_chain_mass_model.py, main.py, utils.py; "
        "Kouzoupis et al. 2018)"
    )

    params_type = ChainParams

    # -- sizes that grow with the number of masses ------------------------------------------
    @property
    def n_masses(self) -> int:
        return int(self.params.masses)

    @property
    def n_free(self) -> int:
        """``M``: the balls between the fixed one and the controlled end."""
        return self.n_masses - 2

    @property
    def n_x(self) -> int:  # type: ignore[override]
        return 6 * self.n_masses - 9

    @property
    def state_names(self) -> tuple[str, ...]:  # type: ignore[override]
        pos = [f"{c}{j}" for j in range(1, self.n_free + 2) for c in "xyz"]
        return (*pos, *(f"v{c}{j}" for j in range(1, self.n_free + 1) for c in "xyz"))

    @property
    def state_units(self) -> tuple[str, ...]:  # type: ignore[override]
        return ("m",) * (3 * self.n_free + 3) + ("m/s",) * (3 * self.n_free)

    @property
    def u_max(self) -> np.ndarray:
        return np.full(3, self.params.u_max)

    @property
    def x0_low(self) -> np.ndarray:  # type: ignore[override]
        return self.rest_state - self._x0_half_width

    @property
    def x0_high(self) -> np.ndarray:  # type: ignore[override]
        return self.rest_state + self._x0_half_width

    @property
    def _x0_half_width(self) -> np.ndarray:
        return np.repeat([X0_POSITION, X0_VELOCITY], [3 * self.n_free + 3, 3 * self.n_free])

    @property
    def end_position(self) -> np.ndarray:
        """Where the controlled end rests in the example's target."""
        p = self.params
        return np.array([p.stretch * p.L * (self.n_masses - 1), 0.0, 0.0])

    # -- the model ----------------------------------------------------------------------------
    def derivative(self, x: Any, u: Any, ops: Ops) -> Any:
        p, free = self.params, self.n_free
        c = ops.split(x)
        pos = [(0.0, 0.0, 0.0), *(c[3 * j : 3 * j + 3] for j in range(free + 1))]  # p_0 .. p_{M+1}
        vel = c[3 * free + 3 :]
        acc: list[list[Any]] = [[0.0, 0.0, -p.g] for _ in range(free)]
        for j in range(free + 1):  # link j joins p_j and p_{j+1}
            d = [pos[j + 1][k] - pos[j][k] for k in range(3)]
            scale = p.D / p.m * (1 - p.L / ops.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2))
            for k in range(3):
                if j < free:  # pulls ball j+1 back towards p_j
                    acc[j][k] = acc[j][k] - scale * d[k]
                if j > 0:  # and ball j forward
                    acc[j - 1][k] = acc[j - 1][k] + scale * d[k]
        return ops.join([*vel, *ops.split(u), *(a for ball in acc for a in ball)])

    @cached_property
    def rest_state(self) -> np.ndarray:
        """The hanging steady state with the end at :attr:`end_position` (Newton on ``dv/dt = 0``)."""
        free = self.n_free
        pos = casadi.SX.sym("p", 3 * free)
        x = casadi.vertcat(pos, self.end_position, np.zeros(3 * free))
        acc = self.derivative(x, np.zeros(3), casadi_ops)[3 * free + 3 :]
        # an unusable parameter set is a ProblemError below, not CasADi's warnings on stderr
        options = {"abstol": 1e-13, "max_iter": 100, "show_eval_warnings": False}
        newton = casadi.rootfinder("chain_rest", "newton", casadi.Function("dv", [pos], [acc]), options)
        # start from the straight line, sagging: Newton then finds the hanging (stable) branch
        s = np.arange(1, free + 1) / (free + 1)
        guess = np.outer(s, self.end_position) - np.outer(s * (1 - s), [0.0, 0.0, self.end_position[0]])
        solution = np.asarray(newton(guess.reshape(-1))).reshape(-1)
        if not newton.stats()["success"] or not np.all(np.isfinite(solution)):
            raise ProblemError(f"chain: no steady state found for parameters {self.params.as_dict()}")
        return np.concatenate([solution, self.end_position, np.zeros(3 * free)])

    def target(self, psi: Any, ops: Ops) -> list[Any]:
        """The rest positions turned by ``psi`` about the vertical axis through the fixed ball."""
        cos, sin = ops.cos(psi), ops.sin(psi)
        rest = self.rest_state
        out = []
        for j in range(self.n_free + 1):
            x, y, z = rest[3 * j : 3 * j + 3]
            out += [cos * x - sin * y, sin * x + cos * y, z]
        return out

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        free = self.n_free
        c = ops.split(x_next)
        (psi,) = ops.split(r)
        target = self.target(psi, ops)
        weights = [1.0] * (3 * free) + [float(free + 1)] * 3  # the end's position: M + 1
        cost = sum(w * (c[k] - t) ** 2 for k, (w, t) in enumerate(zip(weights, target, strict=True)))
        cost = cost + sum(v**2 for v in c[3 * free + 3 :])
        return cost + self.params.w_u * sum(uj**2 for uj in ops.split(u))
