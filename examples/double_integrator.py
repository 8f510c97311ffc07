"""A problem of your own: a double integrator tracking a reference position.

Use it by import path, no registration needed::

    harness solve --problem examples.double_integrator:DoubleIntegrator --x0 1,0 --ref 0,0,0,0,0
    harness build-dataset --problem examples.double_integrator:DoubleIntegrator:dt=0.05 ...

or register it for ``--problem double-integrator`` in your package's ``pyproject.toml``::

    [project.entry-points."harness.problems"]
    double-integrator = "examples.double_integrator:DoubleIntegrator"
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from harness.ops import Ops
from harness.problems import Params, Problem


@dataclasses.dataclass(frozen=True)
class DoubleIntegratorParams(Params):
    dt: float = 0.1
    u_max: float = 1.0
    w_u: float = 0.1


class DoubleIntegrator(Problem):
    name = "double-integrator"
    n_x = 2
    n_u = 1
    state_names = ("position", "velocity")
    x0_low = np.array([-1.0, -0.5])
    x0_high = np.array([1.0, 0.5])

    params_type = DoubleIntegratorParams

    @property
    def u_max(self) -> np.ndarray:
        return np.array([self.params.u_max])

    # Written once with `ops`: the solvers (CasADi), training (torch) and simulation (numpy) all use it.
    def step(self, x: Any, u: Any, ops: Ops) -> Any:
        p, v = ops.split(x)
        (a,) = ops.split(u)
        return ops.join([p + self.dt * v, v + self.dt * a])

    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        p, _ = ops.split(x_next)
        (ref,) = ops.split(r)
        (a,) = ops.split(u)
        return (p - ref) ** 2 + self.params.w_u * a**2
