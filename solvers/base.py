"""The exact-solver contract: one ``solve`` per (x0, r, N), one :class:`Solution` back."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from harness.errors import HarnessError


class SolverError(HarnessError):
    """A solver name, option or input that cannot be used."""


@dataclass
class Solution:
    """An N-step solve. ``u (N, n_u)``; ``x (N+1, n_x)`` is the model rollout of ``u`` from ``x0``.

    ``cost`` is ``V = sum_i l(x_i, r_i, u_{i-1})`` of the returned (bounded) controls.
    ``success`` is the solver's own word; a failed solve keeps its last iterate.
    ``bound_violation`` is how far the raw iterate left ``[u_min, u_max]`` before clipping and
    ``defect`` how far its states left the rollout of its controls, each relative to what it
    left (over ``max(1, |bound|)`` and ``max(1, |x|)``: :func:`harness.solvers.certificate.relative_excess`,
    whose tolerance is the certificate's primal one). ``certificate`` is the
    harness's own verdict (:mod:`harness.solvers.certificate`), attached by :func:`solvers.get_solver`,
    and ``search`` how the starts of :mod:`harness.solvers.starts` found it (None: one solve).
    """

    u: np.ndarray
    x: np.ndarray
    cost: float
    status: str
    success: bool
    iterations: int
    solve_time_s: float
    solver: str = ""
    bound_violation: float = 0.0
    defect: float = 0.0
    certificate: Any = None
    search: Any = None

    @property
    def horizon(self) -> int:
        return int(self.u.shape[0])

    @property
    def certified(self) -> bool:
        """Certified optimal; a solution without a certificate is not."""
        return self.certificate is not None and self.certificate.certified

    @property
    def verdict(self) -> str:
        return self.certificate.verdict if self.certificate is not None else "uncertified"

    def as_dict(self) -> dict[str, Any]:
        """JSON-able record (the keys `harness solve --json` prints)."""
        return {
            "horizon": self.horizon,
            "u": self.u.reshape(-1).tolist(),
            "x": self.x.tolist(),
            "cost": float(self.cost),
            "status": self.status,
            "success": bool(self.success),
            "verdict": self.verdict,
            **(self.certificate.residuals() if self.certificate is not None else {}),
            **(self.search.as_dict() if self.search is not None else {}),
            "iterations": int(self.iterations),
            "solve_time_s": float(self.solve_time_s),
            "solver": self.solver,
        }


class Solver(Protocol):
    """An exact N-step MPC solver for one problem."""

    name: str

    def solve(self, x0: np.ndarray, ref: np.ndarray, horizon: int, warm: Solution | None = None) -> Solution:
        """Solve the ``horizon``-step problem from ``x0`` with ``ref[:horizon]``."""
        ...
