"""The policy as every check of a verify run sees it: each answer held to the output contract and
its bound violations counted, so the bounds check judges every control the run produced.

Not a check itself: :mod:`harness.checks.base` hands it to every check, and
:mod:`harness.checks.bounds` reports what it saw.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from harness.policies.base import Policy, PolicyError, checked_controls


class BoundsMonitor:
    """A :class:`~harness.policies.base.Policy` that forwards to ``policy``, holds every answer to the
    output contract (:func:`~harness.policies.base.checked_controls`) and records bound violations.

    ``inf`` is a violation; NaN is a missing answer (a fixed-horizon backend leaves the columns it
    has no network for NaN), counted as ``missing``: the check that needed the column fails there.
    """

    def __init__(self, policy: Policy, tol: float = 1e-9) -> None:
        self.policy = policy
        self.name = policy.name
        self.problem = policy.problem
        self.max_cycles = policy.max_cycles
        self.tol = tol
        self.controls_checked = 0
        self.violations = 0
        self.missing = 0
        self.worst_excess = 0.0
        self.u_seen_min = np.full(policy.problem.n_u, np.inf)
        self.u_seen_max = np.full(policy.problem.n_u, -np.inf)
        #: the output is ``mid + half tanh(y)`` (then clipped for float rounding only)
        self.squashed = bool(getattr(policy, "squashed", False))
        self.pre = {"outside": 0, "deep": 0, "at_bound": 0, "max_y": 0.0}
        if callable(getattr(policy, "controller", None)):  # a stateful one (the safety layer's)
            self.controller = lambda: MonitoredController(self, policy.controller())

    #: forwards ``cycles`` to the policy; every column it answered is recorded (a column-selective
    #: policy answers only those asked: its NaN columns are not missing answers)
    column_selective = True

    def controls(self, x0: np.ndarray, ref: np.ndarray, cycles: list[int] | None = None) -> np.ndarray:
        u = checked_controls(self.policy, x0, ref, cycles)
        selected = cycles is not None and getattr(self.policy, "column_selective", False)
        self.record(u[:, [c - 1 for c in sorted(set(cycles))]] if selected else u)
        return u

    def record(self, u: np.ndarray) -> None:
        pb = self.problem
        flat = np.asarray(u, dtype=float).reshape(-1, pb.n_u)
        nan = np.isnan(flat)
        excess = np.where(nan, -np.inf, np.maximum(flat - pb.u_max, pb.u_min - flat))
        self.controls_checked += int(np.sum(~nan))
        self.missing += int(np.sum(nan))
        self.violations += int(np.sum(excess > self.tol))
        if flat.size:
            self.worst_excess = max(self.worst_excess, float(np.max(excess)))
            finite = np.isfinite(flat)
            self.u_seen_min = np.minimum(self.u_seen_min, np.where(finite, flat, np.inf).min(axis=0))
            self.u_seen_max = np.maximum(self.u_seen_max, np.where(finite, flat, -np.inf).max(axis=0))
        if self.squashed and flat.size:
            self._record_pre_saturation(flat[~nan.any(axis=1)])

    def _record_pre_saturation(self, u: np.ndarray) -> None:
        pb = self.problem
        mid, half = (pb.u_max + pb.u_min) / 2, (pb.u_max - pb.u_min) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            y = np.abs(np.arctanh(np.clip((u - mid) / half, -1.0, 1.0)))
        finite = y[np.isfinite(y)]
        self.pre["outside"] += int(np.sum(y > 1.0))
        self.pre["deep"] += int(np.sum(y > 3.0))
        self.pre["at_bound"] += int(np.sum(~np.isfinite(y)))
        if finite.size:
            self.pre["max_y"] = max(self.pre["max_y"], float(finite.max()))

    def pre_saturation(self) -> dict[str, object] | None:
        """The excursion summary (see the module docstring); None for a policy that is not squashed."""
        if not self.squashed:
            return None
        n = max(self.controls_checked, 1)
        half = (self.problem.u_max - self.problem.u_min) / 2
        return {
            "outputs": self.controls_checked,
            "share_linear_outside": self.pre["outside"] / n,
            "share_deep_saturation": self.pre["deep"] / n,
            "at_bound_to_float_precision": self.pre["at_bound"],
            "max_abs_preactivation": self.pre["max_y"],
            "max_linear_excess": (half * max(self.pre["max_y"] - 1.0, 0.0)).tolist(),
        }


class MonitoredController:
    """A policy's own closed-loop controller (the safety layer's, with its fallback memory) as the
    closed loops run it, each control recorded by the monitor: without it they ran the policy's
    memoryless ``controls`` instead of the controller it deploys."""

    def __init__(self, monitor: BoundsMonitor, inner: Any) -> None:
        self.monitor, self.inner = monitor, inner

    def control(self, k: int, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        u = np.asarray(self.inner.control(k, x, ref), dtype=float)
        if u.shape != (x.shape[0], self.monitor.problem.n_u):
            want = (x.shape[0], self.monitor.problem.n_u)
            raise PolicyError(f"{self.monitor.name}: its controller gave shape {u.shape}, not {want}")
        self.monitor.record(u)
        return u
