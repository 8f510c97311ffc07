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

``filter:SPEC`` is the same layer with a one-step predictive safety filter inside the candidate:
each control ``pi^(L-i)(x_i)`` that would break a path constraint at ``x_(i+1)`` is replaced by the
smallest change of it (in units of the control range) that keeps them, found by a QP on the
constraints linearised at the control (:class:`Projection`); the candidate so made is checked,
and falls back, as above, so the guarantee is the same. A policy that rides a constraint (the
double integrator's speed limit, which the exact optimum rides) keeps its own candidates instead
of losing them to the fallback for an overshoot of 1e-3.

The price is latency: a candidate is L policy calls (for RMPC ``pi^c`` costs c cycles, so
``L (L+1) / 2`` cycles instead of L) and L model steps, measured by the safety benchmark.

Open-loop queries (``controls``, e_N) have no memory: column c is the policy's ``pi^c`` where its
candidate of horizon c is safe, else the backup controller's control where the state is in the
terminal set, else the policy's (unsafe) control.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi
import numpy as np
from harness.policies.base import Policy, PolicyError, ask, check_inputs

from harness.ops import numpy_ops
from harness.problems import Problem

#: a candidate is safe when every ``h_j <= TOL`` (the constraints check's own tolerance) and every
#: control is within its bounds up to TOL of their range
TOL = 1e-6
#: the filter's projected control keeps this share of each path constraint's scale clear of it, so
#: the exact check still passes where ``h`` curves away from its linearisation
FILTER_MARGIN = 1e-4
#: linearise-and-project rounds per control (one is exact for a constraint affine in u)
FILTER_ROUNDS = 3


@dataclass
class SafetyCounts:
    """What the layer applied, step by step over every trajectory."""

    candidate: int = 0
    fallback: int = 0
    backup: int = 0
    unsafe: int = 0
    #: the filter: candidate controls it changed (applied or not)
    projected: int = 0

    def as_dict(self) -> dict[str, int]:
        return {
            "candidate": self.candidate,
            "fallback": self.fallback,
            "backup": self.backup,
            "unsafe": self.unsafe,
            "projected": self.projected,
        }


class Projection:
    """The smallest change of a control (in units of each control's range) that keeps the next
    state's path constraints, ``h(f(x, u + d), u + d) <= -margin`` within the bounds: a QP on ``h``
    linearised at ``u`` (qpsolvers' DAQP), again while ``h`` curves; the caller checks the result
    exactly. Controls that keep the constraints are not touched."""

    def __init__(self, problem: Problem) -> None:
        x, u = casadi.SX.sym("x", problem.n_x), casadi.SX.sym("u", problem.n_u)
        h = problem.casadi_constraints(problem.casadi_step(x, u), u)
        self.linear = casadi.Function("dh", [x, u], [h, casadi.densify(casadi.jacobian(h, u))])
        self.problem = problem
        self.margin = FILTER_MARGIN * np.maximum(1.0, np.abs(problem.constraint_scale))
        self.weight = np.diag(1.0 / (problem.u_max - problem.u_min) ** 2)

    def __call__(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, int]:
        """``u (K, n_u)`` at ``x (K, n_x)`` with every control that breaks a constraint projected,
        and how many were."""
        import qpsolvers

        pb = self.problem
        h = np.asarray(pb.constraints(pb.step(x, u, numpy_ops), u, numpy_ops), dtype=float)
        finite = np.all(np.isfinite(x), axis=-1) & np.all(np.isfinite(u), axis=-1)
        rows = np.flatnonzero(np.any(h > 0, axis=-1) & finite)
        out = u.copy()
        for k in rows:
            v = u[k].copy()
            for _ in range(FILTER_ROUNDS):
                hk, jac = (np.asarray(a, dtype=float) for a in self.linear(x[k], v))
                if np.all(hk.ravel() <= 0):
                    break
                d = qpsolvers.solve_qp(
                    self.weight, np.zeros(pb.n_u), jac, -self.margin - hk.ravel(),
                    lb=pb.u_min - v, ub=pb.u_max - v, solver="daqp",
                )  # fmt: skip
                if d is None:  # no control keeps them: left to the check (the fallback)
                    break
                v = v + d
            out[k] = v
        return out, len(rows)


class SafetyLayer:
    """``safe:SPEC``: the policy ``SPEC`` behind the safety-augmented scheme (module doc)."""

    def __init__(self, policy: Policy, tol: float = TOL, project: bool = False) -> None:
        self.policy = policy
        self.problem: Problem = policy.problem
        self.max_cycles = policy.max_cycles
        self.name = f"{'filter' if project else 'safe'}({policy.name})"
        self.tol = tol
        self.counts = SafetyCounts()
        #: ``filter:SPEC``: each candidate control projected onto the next step's constraints
        self.projection = Projection(self.problem) if project and self.problem.n_h else None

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
            if self.projection is not None:
                u, changed = self.projection(xs[-1], u)
                self.counts.projected += changed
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
        """``(B, C, n_u)``: without memory, each column's candidate checked, the backup where not safe;
        a safe column is its candidate's first control (the filter's projection, if any)."""
        x0, ref = check_inputs(self, x0, ref)
        out = np.asarray(self.policy.controls(x0, ref), dtype=float).copy()
        inside = self.in_terminal_set(x0)
        fallback = np.asarray(self.problem.backup(x0, numpy_ops), dtype=float) if inside.any() else None
        for c in range(1, ref.shape[1] + 1):
            u, x = self.candidate(x0, ref[:, :c])
            safe = self.safe(u, x)
            out[safe, c - 1] = u[safe, 0]
            replace = ~safe & inside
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
        before = layer.counts.projected
        cu[ok], cx[ok] = layer.candidate(x[ok], ref[ok])
        self.counts.projected += layer.counts.projected - before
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


#: the layers by spec prefix: whether each projects its candidates' controls (``filter:``) or not
LAYERS = {"safe": False, "filter": True}


def safety_layer(policy: Any, project: bool = False) -> SafetyLayer:
    """``policy`` behind the layer, with the filter's projection if ``project`` (a
    :class:`PolicyError` for one that cannot be wrapped: a layer already, or a policy without
    ``pi^c`` for every ``c``, which no candidate can be made from)."""
    if isinstance(policy, SafetyLayer):
        raise PolicyError(f"{policy.name} already has a safety layer")
    horizons = getattr(policy, "horizons", None)
    n = min(policy.max_cycles, policy.problem.N_max)
    if horizons is not None and not set(range(1, n + 1)) <= set(horizons):
        raise PolicyError(
            f"the safety layer's candidate needs pi^c for every c = 1..{n}; {policy.name} answers for "
            f"{sorted(horizons)} only (train the mlp bank with --horizon 1-{n})"
        )
    return SafetyLayer(policy, project=project)
