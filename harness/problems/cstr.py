"""do-mpc's continuous stirred-tank reactor (CSTR): track the concentration of B.

The reactions A -> B -> C and 2A -> D in a jacketed tank: states ``[C_a, C_b, T_R, T_K]`` (mol/l,
mol/l, degC in the reactor and the jacket), inputs ``F`` (feed flow over reactor volume, 1/h) in
[5, 100] and ``Q_dot`` (heat into the jacket) in [-8500, 0] kJ/h: asymmetric, ``u_min != -u_max``.
Parameters, rates and bounds are do-mpc's (``examples/CSTR/template_model.py`` and
``template_mpc.py``), the uncertain ``alpha`` and ``beta`` at their nominal 1.0 (do-mpc's unused
``R_gas`` is left out). :meth:`CSTR.rhs` is do-mpc's right-hand side in do-mpc's units.

Units and scaling, the two departures from do-mpc's variables:

- do-mpc's model runs in hours with ``t_step = 0.005 h``; the harness's ``dt`` is in seconds, so
  ``dt = 18 s`` and :meth:`CSTR.derivative` is the right-hand side over 3600.
- the control ``Q_dot`` is in MJ/h, bounds [-8.5, 0] (``F`` keeps 1/h). In kJ/h the NLP is too
  badly scaled: sqpmethod certified none of 12 sampled solves at N = 20 (it creeps along at its
  dual tolerance, 1e-9 per kJ/h; 18 of 20 in MJ/h), and every solver's absolute tolerance is 8500
  times looser in the certificate's range-scaled units. do-mpc scales its own NLP for the same
  reason (``Q_dot`` by 2000).

Each period is ``substeps = 4`` RK4 steps: the fastest modes (about -185 1/h, the jacket and
``F`` up to 100 1/h) give ``h lambda = -0.23`` per step; one period's error against Radau is
below 1e-5 of each state's range (6.7e-6 measured, ``tests/test_problem_cstr.py``); two steps
leave 1.3e-4, one 2.7e-3.

Cost: do-mpc tracks ``C_b = 0.6`` with ``(C_b - 0.6)^2`` and penalises input *rates* (``F: 0.1``,
``Q_dot: 1e-3``); the harness's stage cost ``l(x_i, r_i, u_{i-1})`` has no rate term, so it is
``(C_b,i - r_i)^2 + w_u |z|^2`` with ``z`` each input's distance from the middle of its range over
that range and ``w_u = 1e-2``: a small regulariser (steady-state offset 1e-3 to 2.5e-3 mol/l) that
keeps the problem strictly convex in the inputs. Centred at zero instead, the ``Q_dot`` penalty
would put its minimiser on the bound ``Q_dot = 0``, a degenerate active bound (zero multiplier) on
which interior-point solvers stop short (3 of 200 ipopt solves uncertified). At the horizon's end
the regulariser pulls ``F`` up, so ``C_a <= 2`` is often active at ``x_N``.

State bounds are hard path constraints ``h(x_i) <= 0``, both sides, each over its box's width
(O(1), so the certificate's absolute activity tolerance is a share of the range): ``C_a, C_b`` in
[0.1, 2] mol/l, ``T_R, T_K`` in [50, 140] degC. do-mpc bounds ``T_R <= 140`` softly (penalty 1e2);
here it is hard like the others.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from harness.ops import Ops
from harness.problems.base import ContinuousTimeProblem, Params, param

#: do-mpc's model is in hours, the harness's dt in seconds
SECONDS_PER_HOUR = 3600.0
#: the control Q_dot is in MJ/h, do-mpc's model takes kJ/h
KJ_PER_MJ = 1000.0


#: the temperatures the model is meant for [degC]: the Arrhenius rates divide by ``T_R + 273.15``
#: (absolute zero is far below), and a liquid-phase reactor does not run at a thousand degrees
T_LOWEST, T_HIGHEST = -100.0, 1000.0


@dataclasses.dataclass(frozen=True)
class CSTRParams(Params):
    """Rates, enthalpies and temperatures as do-mpc has them; the heat balances divide by
    ``Rou Cp V_R`` and ``m_k Cp_k`` (> 0), the Arrhenius terms by the absolute temperature
    (temperatures from -100 to 1000 degC), and the utility and the constraints by the width
    of each input and state box (bounds that do not cross)."""

    ordered = (
        ("F_min", "F_max"),
        ("Q_min", "Q_max"),
        ("C_a_min", "C_a_max"),
        ("C_b_min", "C_b_max"),
        ("T_R_min", "T_R_max"),
        ("T_K_min", "T_K_max"),
    )

    K0_ab: float = param(1.287e12, ge=0, le=1e15)  # [1/h]
    K0_bc: float = param(1.287e12, ge=0, le=1e15)  # [1/h]
    K0_ad: float = param(9.043e9, ge=0, le=1e13)  # [l/(mol h)]
    E_A_ab: float = param(9758.3, ge=0, le=1e7)  # activation energy over R [K]
    E_A_bc: float = param(9758.3, ge=0, le=1e7)  # [K]
    E_A_ad: float = param(8560.0, ge=0, le=1e7)  # [K]
    H_R_ab: float = param(4.2, ge=-1e4, le=1e4)  # reaction enthalpy [kJ/mol A]
    H_R_bc: float = param(-11.0, ge=-1e4, le=1e4)  # [kJ/mol B] exothermic
    H_R_ad: float = param(-41.85, ge=-1e4, le=1e4)  # [kJ/mol A] exothermic
    Rou: float = param(0.9342, ge=1e-3, le=1e3)  # density [kg/l]
    Cp: float = param(3.01, ge=1e-3, le=1e3)  # heat capacity [kJ/(kg K)]
    Cp_k: float = param(2.0, ge=1e-3, le=1e3)  # coolant heat capacity [kJ/(kg K)]
    A_R: float = param(0.215, ge=0, le=215)  # reactor wall area [m^2]
    V_R: float = param(10.01, ge=0.01, le=1e4)  # reactor volume [l]
    m_k: float = param(5.0, ge=5e-3, le=5e3)  # coolant mass [kg]
    T_in: float = param(130.0, ge=T_LOWEST, le=T_HIGHEST)  # inflow temperature [degC]
    K_w: float = param(4032.0, ge=0, le=4e6)  # heat transfer coefficient [kJ/(h m^2 K)]
    C_A0: float = param(5.1, ge=0, le=100)  # feed concentration of A, (5.7 + 4.5) / 2 [mol/l]
    alpha: float = param(1.0, ge=0, le=10)  # uncertain factor on E_A_ad (nominal)
    beta: float = param(1.0, ge=0, le=10)  # uncertain factor on K0_ab (nominal)
    t_step: float = param(0.005, ge=1e-4, le=0.1)  # sampling period [h] (do-mpc's t_step; dt = 18 s)
    F_min: float = param(5.0, ge=0, le=1e5)  # [1/h]
    F_max: float = param(100.0, ge=0.1, le=1e5)
    Q_min: float = param(-8500.0, ge=-1e7, le=1e7)  # [kJ/h]
    Q_max: float = param(0.0, ge=-1e7, le=1e7)
    C_a_min: float = param(0.1, ge=0, le=100)  # [mol/l]
    C_a_max: float = param(2.0, ge=1e-3, le=100)
    C_b_min: float = param(0.1, ge=0, le=100)
    C_b_max: float = param(2.0, ge=1e-3, le=100)
    T_R_min: float = param(50.0, ge=T_LOWEST, le=T_HIGHEST)  # [degC]
    T_R_max: float = param(140.0, ge=T_LOWEST, le=T_HIGHEST)
    T_K_min: float = param(50.0, ge=T_LOWEST, le=T_HIGHEST)
    T_K_max: float = param(140.0, ge=T_LOWEST, le=T_HIGHEST)
    w_u: float = param(1e-2, ge=0, le=10)  # input regularisation, per input range squared


#: the bounded states, in order, as (name, lower bound field, upper bound field)
STATE_BOUNDS = (
    ("C_a", "C_a_min", "C_a_max"),
    ("C_b", "C_b_min", "C_b_max"),
    ("T_R", "T_R_min", "T_R_max"),
    ("T_K", "T_K_min", "T_K_max"),
)


class CSTR(ContinuousTimeProblem):
    name = "cstr"
    n_x = 4
    n_u = 2
    state_names = ("C_a", "C_b", "T_R", "T_K")
    state_units = ("mol/l", "mol/l", "degC", "degC")
    control_names = ("F", "Q_dot")
    control_units = ("1/h", "MJ/h")
    reference_names = ("C_b_ref",)
    integrator = "rk4"
    substeps = 4
    N_max = 20
    sampler_file = "cstr.toml"
    closed_loop_reference = "constant:value=0.6"
    source = (
        "do-mpc, examples/CSTR/template_model.py (model, parameters) and examples/CSTR/template_mpc.py "
        "(bounds, t_step = 0.005 h, n_horizon = 20, C_b set-point 0.6)"
    )
    x0_low = np.array([0.6, 0.4, 125.0, 120.0])
    x0_high = np.array([1.0, 0.6, 138.0, 135.0])
    ref_low = 0.5
    ref_high = 0.9

    params_type = CSTRParams

    def __init__(self, params: CSTRParams | None = None) -> None:
        super().__init__(params)
        p = self.params
        self.constraint_names = tuple(
            name
            for s, lo, hi in STATE_BOUNDS
            for name in (f"{s} >= {getattr(p, lo):g}", f"{s} <= {getattr(p, hi):g}")
        )

    @property
    def dt(self) -> float:
        return self.params.t_step * SECONDS_PER_HOUR

    @property
    def u_min(self) -> np.ndarray:
        return np.array([self.params.F_min, self.params.Q_min / KJ_PER_MJ])

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.params.F_max, self.params.Q_max / KJ_PER_MJ])

    def rhs(self, x: Any, flow: Any, q_dot: Any, ops: Ops) -> Any:
        """do-mpc's ``set_rhs`` expressions in do-mpc's units: per hour, ``q_dot`` in kJ/h."""
        p = self.params
        c_a, c_b, t_r, t_k = ops.split(x)
        k_1 = p.beta * p.K0_ab * ops.exp(-p.E_A_ab / (t_r + 273.15))
        k_2 = p.K0_bc * ops.exp(-p.E_A_bc / (t_r + 273.15))
        k_3 = p.K0_ad * ops.exp(-p.alpha * p.E_A_ad / (t_r + 273.15))
        t_dif = t_r - t_k
        return ops.join(
            [
                flow * (p.C_A0 - c_a) - k_1 * c_a - k_3 * c_a**2,
                -flow * c_b + k_1 * c_a - k_2 * c_b,
                (k_1 * c_a * p.H_R_ab + k_2 * c_b * p.H_R_bc + k_3 * c_a**2 * p.H_R_ad) / (-p.Rou * p.Cp)
                + flow * (p.T_in - t_r)
                + (p.K_w * p.A_R * -t_dif) / (p.Rou * p.Cp * p.V_R),
                (q_dot + p.K_w * p.A_R * t_dif) / (p.m_k * p.Cp_k),
            ]
        )

    def derivative(self, x: Any, u: Any, ops: Ops) -> Any:
        """``dx/dt`` per second (the harness's time unit): do-mpc's rhs over 3600."""
        flow, q_dot = ops.split(u)
        return self.rhs(x, flow, q_dot * KJ_PER_MJ, ops) / SECONDS_PER_HOUR

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        p = self.params
        _, c_b, _, _ = ops.split(x_next)
        (ref,) = ops.split(r)
        low, high = self.u_min, self.u_max
        z = [(v - (lo + hi) / 2) / (hi - lo) for v, lo, hi in zip(ops.split(u), low, high, strict=True)]
        return (c_b - ref) ** 2 + p.w_u * (z[0] ** 2 + z[1] ** 2)

    def constraints(self, x_next: Any, u: Any, ops: Ops) -> Any:
        """Both sides of every state box, in units of the box's width."""
        p = self.params
        out = []
        for value, (_, lo, hi) in zip(ops.split(x_next), STATE_BOUNDS, strict=True):
            low, high = getattr(p, lo), getattr(p, hi)
            out += [(low - value) / (high - low), (value - high) / (high - low)]
        return ops.join(out)
