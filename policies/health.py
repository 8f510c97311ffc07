"""Training health: a run that stops learning says so instead of finishing "successfully".

A run can die without diverging. Its bounded outputs ``mid + half tanh(y)`` are driven so far
out that ``tanh'(y) = 1 - tanh(y)^2`` vanishes (in float32 ``tanh`` is exactly 1 beyond
``|y| ~ 9``), and then the gradient is gone: the controls, and so ``e_N``, stop moving. The
suite's lr 1e-2 recipe did this on cart-pole and the quadrotor, where e_N stayed identical to
1e-16 for thousands of iterations.

Every record of a run measures the policy on a fixed probe batch drawn from its sampler:

- ``saturated``: the share of probe outputs with ``tanh' < SATURATED`` (their gradient is 10^4
  times smaller than at the centre). Optimal controls often sit on a bound, so a share from
  ``SATURATION_WARNING`` on is a warning, not a failure by itself;
- ``moved``: the largest change of a probe control since the previous record, in units of its
  control range.

A run is **stalled** when, over the last ``STALL_WINDOW`` records, its probe controls have not
moved by more than ``STALL_MOVE`` (the weights no longer change what the policy does), or at
least ``SATURATION_STALL`` of them stayed saturated (a bang-bang policy whose gradient is gone:
Adam's normalised steps can still flip it between the bounds, so it moves without learning).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: an output is saturated when its tanh derivative is below this (|y| > 5.3)
SATURATED = 1e-4
#: share of saturated probe outputs from which a record warns
SATURATION_WARNING = 0.5
#: share of saturated probe outputs that, held over ``STALL_WINDOW`` records, is a stall
SATURATION_STALL = 0.9
#: records over which unmoving or saturated probe controls mean a stall
STALL_WINDOW = 3
#: the largest probe-control change (share of the control range) that counts as not moving;
#: float32 resolves ~6e-8 of a range, a converged run at the cosine floor still moves ~1e-5
STALL_MOVE = 1e-6
#: probe points a run is measured on
PROBE_SIZE = 256


def tanh_share(u: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """``tanh(y)`` of bounded outputs ``u = mid + half tanh(y)`` (elementwise, in [-1, 1])."""
    mid, half = (u_max + u_min) / 2, (u_max - u_min) / 2
    return np.clip((u - mid) / half, -1.0, 1.0)


def saturation(u: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> float:
    """Share of the outputs (the finite ones: an mlp bank leaves its missing horizons NaN) whose
    tanh derivative is below :data:`SATURATED`."""
    u = np.asarray(u, dtype=np.float64)
    t = tanh_share(u, u_min, u_max)[np.isfinite(u)]
    return float(np.mean(1.0 - t**2 < SATURATED)) if t.size else 0.0


@dataclass
class Health:
    """Watches one run's probe controls record by record; :meth:`verdict` says how it ended."""

    u_min: np.ndarray
    u_max: np.ndarray
    previous: np.ndarray | None = None
    #: ``moved`` of every record so far, oldest first
    moves: list[float] = field(default_factory=list)
    #: ``saturated`` of every record so far, oldest first
    shares: list[float] = field(default_factory=list)

    def measure(self, u: np.ndarray) -> dict[str, Any]:
        """The health fields of one record from the probe controls ``u`` (..., n_u)."""
        u = np.asarray(u, dtype=np.float64)
        span = self.u_max - self.u_min
        rec: dict[str, Any] = {"saturated": round(saturation(u, self.u_min, self.u_max), 6)}
        if self.previous is not None and self.previous.shape == u.shape:
            change = np.abs(u - self.previous) / span
            change = change[np.isfinite(change)]  # the columns it answers for
            moved = float(np.max(change)) if change.size else 0.0
            self.moves.append(moved)
            rec["moved"] = moved
        self.previous = u
        self.shares.append(rec["saturated"])
        status = self.verdict()
        if status != "ok":
            rec["status"] = status
        return rec

    @property
    def frozen(self) -> bool:
        recent = self.moves[-STALL_WINDOW:]
        return len(recent) == STALL_WINDOW and max(recent) <= STALL_MOVE

    @property
    def pinned(self) -> bool:
        recent = self.shares[-STALL_WINDOW:]
        return len(recent) == STALL_WINDOW and min(recent) >= SATURATION_STALL

    def verdict(self) -> str:
        """``stalled``, ``saturated`` (a warning) or ``ok``, from the records so far."""
        if self.frozen or self.pinned:
            return "stalled"
        return "saturated" if self.shares and self.shares[-1] >= SATURATION_WARNING else "ok"

    def explain(self) -> str:
        """One line on a verdict that is not ``ok`` (empty when it is)."""
        status = self.verdict()
        if status == "ok":
            return ""
        share = f"{self.shares[-1]:.0%} of the probe outputs saturated (tanh' < {SATURATED:g})"
        if status == "saturated":
            return f"warning: {share}: their gradient is nearly gone"
        if self.frozen:
            moved = max(self.moves[-STALL_WINDOW:])
            why = (
                f"the controls moved at most {moved:.1e} of their range over the last {STALL_WINDOW} "
                f"records ({share})"
            )
        else:
            why = f"{share}, at least {SATURATION_STALL:.0%} over the last {STALL_WINDOW} records"
        return f"stalled: {why}; the gradient is gone: lower the lr"
