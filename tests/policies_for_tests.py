"""Small policies and problems the check tests load by import path, as a user's own would be."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from harness.policies.base import check_inputs

from harness.ops import Ops
from harness.problems import ContinuousTimeProblem, Params, Problem


class FullThrottle:
    """``u = u_max`` whatever the state or horizon: inside the control bounds, yet it drives a
    state-constrained system (the double integrator's ``|v| <= 1``) through its path constraints."""

    def __init__(self, problem: Problem) -> None:
        self.name = "full-throttle"
        self.problem = problem
        self.max_cycles = 10**6

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        return np.broadcast_to(self.problem.u_max, (x0.shape[0], ref.shape[1], self.problem.n_u)).copy()


def full_throttle(problem: Problem) -> FullThrottle:
    """``load_policy("tests.policies_for_tests:full_throttle", problem)``."""
    return FullThrottle(problem)


@dataclasses.dataclass(frozen=True)
class PendulumParams(Params):
    dt: float = 0.05
    g_over_l: float = 9.81
    u_max: float = 2.0


class Pendulum(Problem):
    """A damped pendulum given as a discrete step only (semi-implicit Euler): no ``derivative``, no
    ``plant_perturbation``, so no mismatched plant can be derived for it."""

    name = "pendulum"
    n_x = 2
    n_u = 1
    state_names = ("theta", "omega")
    x0_low = np.array([-0.5, -0.5])
    x0_high = np.array([0.5, 0.5])
    ref_low = -0.5
    ref_high = 0.5
    N_max = 4
    closed_loop_reference = "constant:value=0.2"

    params_type = PendulumParams

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.params.u_max])

    def step(self, x: Any, u: Any, ops: Ops) -> Any:
        theta, omega = ops.split(x)
        (torque,) = ops.split(u)
        omega_next = omega + self.dt * (-self.params.g_over_l * ops.sin(theta) - 0.1 * omega + torque)
        return ops.join([theta + self.dt * omega_next, omega_next])

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        theta, omega = ops.split(x_next)
        (ref,) = ops.split(r)
        (torque,) = ops.split(u)
        return (theta - ref) ** 2 + 0.01 * omega**2 + 0.01 * torque**2


@dataclasses.dataclass(frozen=True)
class CartParams(Params):
    dt: float = 0.5
    u_max: float = 1.0


class DragCart(ContinuousTimeProblem):
    """A cart with quadratic drag ``dp/dt = v, dv/dt = u - v |v|``, integrated by RK4 in 2 substeps:
    a continuous-time model whose integration error a finer plant can show."""

    name = "drag-cart"
    n_x = 2
    n_u = 1
    state_names = ("p", "v")
    x0_low = np.array([-1.0, -1.0])
    x0_high = np.array([1.0, 1.0])
    integrator = "rk4"
    substeps = 2

    params_type = CartParams

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.params.u_max])

    def derivative(self, x: Any, u: Any, ops: Ops) -> Any:
        _, v = ops.split(x)
        (a,) = ops.split(u)
        return ops.join([v, a - v * ops.abs(v)])

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        p, _ = ops.split(x_next)
        (ref,) = ops.split(r)
        return (p - ref) ** 2


class Raising(FullThrottle):
    """A policy whose own code raises, as a user's can: the harness reports it in one line."""

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        raise ValueError("boom")


def raising(problem: Problem) -> Raising:
    """``load_policy("tests.policies_for_tests:raising", problem)``."""
    return Raising(problem)
