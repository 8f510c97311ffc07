"""Policies with a known answer: exact MPC, the LQ closed form, and the zero policy.

``solver:NAME`` has e_N = 0 by construction and proves the checks; ``zero`` must fail them.
"""

from __future__ import annotations

import numpy as np
from harness.policies.base import PolicyError, check_inputs
from harness.solvers import SolverError, get_solver

from harness.problems import Problem


class SolverPolicy:
    """Exact MPC as a policy: column c-1 is ``u0`` of the c-step solve (cold-started, so an
    answer depends on its arguments only). Column-selective: every column is a solve."""

    column_selective = True

    def __init__(self, problem: Problem, solver: str, options: dict | None = None) -> None:
        try:
            self.solver = get_solver(solver, problem, options)
        except SolverError as err:
            raise PolicyError(str(err)) from None
        self.name = f"solver:{solver}"
        self.problem = problem
        self.max_cycles = 10**6

    def controls(self, x0: np.ndarray, ref: np.ndarray, cycles: list[int] | None = None) -> np.ndarray:
        """Every column, or only ``cycles`` (the others NaN)."""
        x0, ref = check_inputs(self, x0, ref)
        wanted = range(1, ref.shape[1] + 1) if cycles is None else sorted(set(cycles))
        if any(not 1 <= c <= ref.shape[1] for c in wanted):
            raise PolicyError(f"cycles must be in 1..{ref.shape[1]}, got {list(wanted)}")
        out = np.full((x0.shape[0], ref.shape[1], self.problem.n_u), np.nan)
        for b in range(x0.shape[0]):
            for c in wanted:
                out[b, c - 1] = self.solver.solve(x0[b], ref[b], c).u[0]
        return out


class ClosedFormPolicy:
    """The exact optimum of a problem with a closed form (``lq``): the oracle policy."""

    def __init__(self, problem: Problem) -> None:
        if not hasattr(problem, "optimal_controls"):
            raise PolicyError(f"problem {problem.name!r} has no closed-form optimum")
        self.name = "closed-form"
        self.problem = problem
        self.max_cycles = 10**6

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        cols = [self.problem.optimal_controls(x0, ref, c)[:, 0] for c in range(1, ref.shape[1] + 1)]
        return np.stack(cols, axis=1)


class ZeroPolicy:
    """Always zero: a test backend that every meaningful check must fail."""

    def __init__(self, problem: Problem) -> None:
        self.name = "zero"
        self.problem = problem
        self.max_cycles = 10**6

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)
        return np.zeros((x0.shape[0], ref.shape[1], self.problem.n_u))
