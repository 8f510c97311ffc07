"""A policy of your own: a saturated state-feedback law for the vehicle.

Anything with ``name``, ``problem``, ``max_cycles`` and ``controls(x0, ref)`` is a policy;
verify it by import path::

    harness verify --policy examples.my_policy:factory --dataset DATASET --out reports/mine

``controls`` gets ``x0 (B, n_x)`` and ``ref (B, C, n_r)`` and returns ``(B, C, n_u)``, where
column ``c-1`` is the policy's answer for the c-step problem. This law ignores the horizon
(every column is the same), which the Bellman and e_N checks will expose.
"""

from __future__ import annotations

import numpy as np
from harness.policies.base import check_inputs

from harness.problems import Problem, get_problem


class SaturatedFeedback:
    def __init__(self, problem: Problem, gain: tuple[float, ...] = (-0.08, -0.5, -0.05, -0.1)) -> None:
        self.name = "saturated-feedback"
        self.problem = problem
        self.max_cycles = 10**6
        self.gain = np.asarray(gain)

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        x0, ref = check_inputs(self, x0, ref)  # shapes and NaN checks shared by every backend
        error = x0 - np.array([1.0, 0.0, 0.0, 0.0]) * ref[:, :1, 0]
        u = np.clip(error @ self.gain, self.problem.u_min, self.problem.u_max)
        return np.repeat(u[:, None, None], ref.shape[1], axis=1)


def factory(problem: Problem | None = None) -> SaturatedFeedback:
    """Called by ``load_policy("examples.my_policy:factory", problem)``."""
    return SaturatedFeedback(problem or get_problem("vehicle"))
