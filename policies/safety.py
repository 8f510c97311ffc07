"""A safety layer for any policy: the safety-augmented scheme of Hose et al. (IEEE TCST 2025).

At each step the wrapped policy proposes a **candidate** sequence for the window's horizon L by
shrinking its horizon along its own prediction on the model: ``u_0 = pi^L(x_0)``,
``u_1 = pi^(L-1)(x_1)``, ... ``u_(L-1) = pi^1(x_(L-1))``. The candidate is **safe** when on the
model every control is within its bounds, every path constraint holds (``h <= tol``) and, where
the problem declares a terminal set, ``x_L`` is in it. Then:

- a safe candidate's first control is applied, and the candidate, shifted by one step and
  extended by the problem's backup controller ``kappa_f`` at its terminal state, becomes the
  **fallback**;
- otherwise the fallback's first control is applied and the fallback is shifted again;
- with no fallback yet, a state inside the terminal set starts one from the backup controller's
  own rollout (safe by invariance); outside it the candidate is applied and the step counted
  **unsafe** (nothing safe is known there).

**The guarantee**, with a declared terminal set that ``kappa_f`` keeps invariant and feasible
(:meth:`~harness.problems.Problem.terminal_set`): on the nominal model, once a safe sequence
exists, every later step satisfies the bounds and path constraints, whatever the policy does
(recursive feasibility: the shifted safe sequence is safe again). Without a terminal set the
fallback ends after L steps (its last control is then held), so constraints are guaranteed
only as long as a safe candidate comes at least once every L steps. On a plant that differs
from the model the fallback is an open-loop prediction and nothing is guaranteed: the
closed-loop check measures what happens.

The price is latency: a candidate is L policy calls (for RMPC ``pi^c`` costs c cycles, so
``L (L+1) / 2`` cycles instead of L) and L model steps, measured by the safety benchmark.

Open-loop queries (``controls``, e_N) have no memory: column c is the policy's ``pi^c`` where its
candidate of horizon c is safe, else the backup controller's control where the state is in the
terminal set, else the policy's (unsafe) control.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from harness.policies.base import Policy, PolicyError, ask, check_inputs

from harness.ops import numpy_ops
from harness.problems import Problem

#: a candidate is safe when every ``h_j <= TOL`` (the constraints check's own tolerance) and every
#: control is within its bounds up to TOL of their range
TOL = 1e-6


@dataclass
class SafetyCounts:
    """What the layer applied, step by step over every trajectory."""

    candidate: int = 0
    fallback: int = 0
    backup: int = 0
    unsafe: int = 0

    def as_dict(self) -> dict[str, int]:
        return {
            "candidate": self.candidate,
            "fallback": self.fallback,
            "backup": self.backup,
            "unsafe": self.unsafe,
        }


class SafetyLayer:
    """``safe:SPEC``: the policy ``SPEC`` behind the safety-augmented scheme (module doc)."""

    def __init__(self, policy: Policy, tol: float = TOL) -> None:
        self.policy = policy
        self.problem: Problem = policy.problem
        self.max_cycles = policy.max_cycles
        self.name = f"safe({policy.name})"
        self.tol = tol
        self.counts = SafetyCounts()

    @property
    def guarantee(self) -> str:
        """Which guarantee holds, and under which assumptions (for reports)."""
        if self.problem.has_terminal_set:
            return (
                "bounds and path constraints hold at every step after the first safe sequence, on the "
                "nominal model (terminal set invariant under the problem's backup controller)"
            )
        return (
            "bounds and path constraints hold on the nominal model while a safe candidate comes at least "
            "once every L steps (no terminal set declared: no recursive feasibility)"
        )

    # -- the model side -------------------------------------------------------------------
    def candidate(self, x: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The shrinking-horizon candidate from ``x (K, n_x)``: controls ``(K, L, n_u)`` and
        predicted states ``(K, L+1, n_x)``, for ``L = ref.shape[1]``."""
        n = ref.shape[1]
        xs, us = [x], []
        fast = getattr(self.policy, "control", None) if x.shape[0] == 1 else None  # a native kernel's pi^c
        for i in range(n):
            c = n - i
            if fast is not None:
                u = np.asarray(fast(xs[-1][0], ref[0, i:]), dtype=float)[None]
            else:
                u = np.asarray(ask(self.policy, xs[-1], ref[:, i:], [c])[:, c - 1], dtype=float)
            us.append(u)
            xs.append(self.problem.step(xs[-1], u, numpy_ops))
        return np.stack(us, axis=1), np.stack(xs, axis=1)

    def safe(self, u: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Per row, whether a sequence ``u (K, L, n_u)`` with states ``x (K, L+1, n_x)`` is safe."""
        pb = self.problem
        span = pb.u_max - pb.u_min
        ok = np.all((u >= pb.u_min - self.tol * span) & (u <= pb.u_max + self.tol * span), axis=(1, 2))
        if pb.n_h:
            h = pb.constraints(x[:, 1:], u, numpy_ops)
            ok &= np.all(h <= self.tol, axis=(1, 2))
        if pb.has_terminal_set:
            ok &= np.all(pb.terminal_set(x[:, -1], numpy_ops) <= self.tol, axis=-1)
        return ok & np.all(np.isfinite(x), axis=(1, 2)) & np.all(np.isfinite(u), axis=(1, 2))

    def in_terminal_set(self, x: np.ndarray) -> np.ndarray:
        if not self.problem.has_terminal_set:
            return np.zeros(x.shape[0], dtype=bool)
        return np.all(self.problem.terminal_set(x, numpy_ops) <= self.tol, axis=-1) & np.all(
            np.isfinite(x), axis=-1
        )

    def backup_rollout(self, x: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The backup controller's sequence from ``x``: controls ``(K, steps, n_u)``, states
        ``(K, steps+1, n_x)``."""
        xs, us = [x], []
        for _ in range(steps):
            u = np.asarray(self.problem.backup(xs[-1], numpy_ops), dtype=float)
            us.append(u)
            xs.append(self.problem.step(xs[-1], u, numpy_ops))
        return np.stack(us, axis=1), np.stack(xs, axis=1)

    def shift(self, u: np.ndarray, x: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """A sequence one step on, ``length`` long: dropped first control, extended at its end by
        the backup controller (or its last control held, with no terminal set)."""
        u, x = u[:, 1:], x[:, 1:]
        while u.shape[1] < length:
            last = x[:, -1]
            more = (
                np.asarray(self.problem.backup(last, numpy_ops), dtype=float)
                if self.problem.has_terminal_set
                else u[:, -1]
                if u.shape[1]
                else np.zeros((x.shape[0], self.problem.n_u))
            )
            u = np.concatenate([u, more[:, None]], axis=1)
            x = np.concatenate([x, self.problem.step(last, more, numpy_ops)[:, None]], axis=1)
        return u[:, :length], x[:, : length + 1]

    # -- the policy protocol --------------------------------------------------------------
    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """``(B, C, n_u)``: without memory, each column's candidate checked, the backup where not safe."""
        x0, ref = check_inputs(self, x0, ref)
        out = np.asarray(self.policy.controls(x0, ref), dtype=float).copy()
        inside = self.in_terminal_set(x0)
        fallback = np.asarray(self.problem.backup(x0, numpy_ops), dtype=float) if inside.any() else None
        for c in range(1, ref.shape[1] + 1):
            u, x = self.candidate(x0, ref[:, :c])
            replace = ~self.safe(u, x) & inside
            if replace.any():
                out[replace, c - 1] = fallback[replace]
        return out

    def controller(self) -> SafeController:
        """A closed-loop controller with its own fallback memory (one per simulation)."""
        return SafeController(self)


@dataclass
class SafeController:
    """The layer in closed loop: ``control(k, x (K, n_x), ref (K, L, n_r)) -> (K, n_u)``."""

    layer: SafetyLayer
    #: the fallback sequences and their predicted states, with which rows have one
    u: np.ndarray | None = None
    x: np.ndarray | None = None
    valid: np.ndarray | None = None
    counts: SafetyCounts = field(default_factory=SafetyCounts)

    def control(self, k: int, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        layer, n = self.layer, ref.shape[1]
        rows = x.shape[0]
        ok = np.all(np.isfinite(x), axis=-1) & np.all(np.isfinite(ref), axis=(-2, -1))
        out = np.full((rows, layer.problem.n_u), np.nan)
        if self.valid is None:
            self.valid = np.zeros(rows, dtype=bool)
            self.u = np.zeros((rows, n, layer.problem.n_u))
            self.x = np.zeros((rows, n + 1, layer.problem.n_x))
        if self.u.shape[1] != n:  # the window changed length: cut or extend the fallbacks
            keep_u = np.concatenate([self.u[:, :1], self.u], axis=1)  # shift drops the first again
            keep_x = np.concatenate([self.x[:, :1], self.x], axis=1)
            self.u, self.x = layer.shift(keep_u, keep_x, n)
        if not ok.any():
            return out
        cu, cx = np.zeros((rows, n, layer.problem.n_u)), np.zeros((rows, n + 1, layer.problem.n_x))
        cu[ok], cx[ok] = layer.candidate(x[ok], ref[ok])
        safe = np.zeros(rows, dtype=bool)
        safe[ok] = layer.safe(cu[ok], cx[ok])
        fallback = ok & ~safe & self.valid
        start = ok & ~safe & ~self.valid & layer.in_terminal_set(np.where(ok[:, None], x, 0.0))
        unsafe = ok & ~safe & ~self.valid & ~start
        if start.any():
            self.u[start], self.x[start] = layer.backup_rollout(x[start], n)
            fallback |= start
        self.u[safe], self.x[safe] = cu[safe], cx[safe]
        out[safe | unsafe] = cu[safe | unsafe, 0]
        out[fallback] = self.u[fallback, 0]
        self.valid = (self.valid | safe | start) & ok
        self.u, self.x = layer.shift(self.u, self.x, n)
        for counts in (self.counts, layer.counts):
            counts.candidate += int(safe.sum())
            counts.fallback += int((fallback & ~start).sum())
            counts.backup += int(start.sum())
            counts.unsafe += int(unsafe.sum())
        return out


def safety_layer(policy: Any) -> SafetyLayer:
    """``policy`` behind the layer (a :class:`PolicyError` for one that cannot be wrapped: a layer
    already, or a policy without ``pi^c`` for every ``c``, which no candidate can be made from)."""
    if isinstance(policy, SafetyLayer):
        raise PolicyError(f"{policy.name} already has a safety layer")
    horizons = getattr(policy, "horizons", None)
    n = min(policy.max_cycles, policy.problem.N_max)
    if horizons is not None and not set(range(1, n + 1)) <= set(horizons):
        raise PolicyError(
            f"the safety layer's candidate needs pi^c for every c = 1..{n}; {policy.name} answers for "
            f"{sorted(horizons)} only (train the mlp bank with --horizon 1-{n})"
        )
    return SafetyLayer(policy)
