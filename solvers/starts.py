"""Structured multistart: a certified optimum of a nonconvex problem is only a local one.

A KKT certificate says a point is a local optimum. On a nonconvex problem (cart-pole, the
quadrotor, the chain, the CSTR, the vehicle with Fiala tyres) one start can fall into a
worse basin than the global one, so an "exact" label would be beaten by a policy. The
starts, in order:

1. the caller's warm start (a neighbouring horizon's solution, or the closed loop's shifted
   previous one), when there is one, else the solver's own cold start;
2. the solver's cold start, when a warm start came first;
3. constant controls at the bounds, at the centre of the box and halfway between the centre
   and each bound (:data:`LEVELS`, each level for every input at once);
4. ``random`` draws uniform in the box (seeded by the point: the same point, the same starts);
5. single shooting from each constant level (:class:`ShootingStarts`), whose optimum the
   solver then polishes unless it is no better than the best so far.

An exhaustive search (a problem not declared convex) solves every start and keeps the certified
solution of least cost (the earliest of a tie); otherwise the starts after the first are
retries. :class:`Search` records how it was found: starts tried, which one won and the gap by
which it beat the first. :func:`horizon_inconsistencies` compares the labels of neighbouring
horizons of one point, which a dataset build uses to re-solve, and its checks to flag, labels
that are local optima.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from harness.solvers.base import Solution, SolverError

#: the constant levels, as shares of the control range from ``u_min``
LEVELS = (0.0, 1.0, 0.5, 0.25, 0.75)
#: what ``--starts`` may say (:meth:`Starts.of_mode`)
START_MODES = ("default", "all", "first")
#: the most random starts a solve (or a stored spec) may ask for
MAX_RANDOM_STARTS = 64
#: a single-shooting optimum with a path constraint above this is not worth polishing
SHOOTING_FEASIBLE = 1e-6
#: solutions whose costs differ by less than this (relative) are the same optimum
TIE_TOL = 1e-9
#: a start's cost this much (relative) below another's is a different, better optimum
GAP_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class Starts:
    """Which starts a solve tries: every one (``exhaustive``) or until one is certified, and how
    many ``random`` draws after the structured ones."""

    exhaustive: bool
    random: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.random, bool) or not isinstance(self.random, int):
            raise SolverError(f"random starts must be an integer, got {self.random!r}")
        if not 0 <= self.random <= MAX_RANDOM_STARTS:
            raise SolverError(f"random starts must be in 0..{MAX_RANDOM_STARTS}, got {self.random}")

    @classmethod
    def default(cls, problem: Any) -> Starts:
        """Every structured start for a problem not declared convex; retries only for a convex one."""
        return cls(exhaustive=not getattr(problem, "convex", False))

    @classmethod
    def of_mode(cls, problem: Any, mode: str, random: int = 0, seed: int = 0) -> Starts:
        """The starts a command line asks for: ``default`` (:meth:`default`), ``all`` (every start)
        or ``first`` (the first certified one; the rest are retries). The seed counts only with
        ``random`` draws, so a spec records only what decides the result."""
        if mode not in START_MODES:
            raise SolverError(f"starts must be one of {', '.join(START_MODES)}, got {mode!r}")
        exhaustive = cls.default(problem).exhaustive if mode == "default" else mode == "all"
        return cls(exhaustive=exhaustive, random=random, seed=seed if random else 0)

    def spec(self) -> dict[str, Any]:
        """What decides the labels (a dataset and the closed-loop cache record it)."""
        return {**dataclasses.asdict(self), "levels": list(LEVELS)}


@dataclasses.dataclass(frozen=True)
class Search:
    """How a solution was found: ``tried`` starts, the winning ``start`` and the ``gap`` by which
    it beat the first start, ``(V_first - V_best) / max(1, |V_best|)`` (NaN when the first start
    was not certified: then ``retried`` says more than a gap would)."""

    tried: int
    start: str
    gap: float
    #: the first start's cost (NaN: not certified), so a later, better start updates the gap
    first_cost: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        return {"starts": self.tried, "start": self.start, "start_gap": self.gap}

    def improved(self, name: str, cost: float | None) -> Search:
        """One more start tried; ``cost`` when it won (certified and cheaper), else None."""
        if cost is None:
            return dataclasses.replace(self, tried=self.tried + 1)
        gap = (self.first_cost - cost) / max(1.0, abs(cost))
        return dataclasses.replace(self, tried=self.tried + 1, start=name, gap=float(gap))


def guess(u: np.ndarray) -> Solution:
    """A control sequence packaged as a warm start."""
    return Solution(
        u=np.asarray(u, dtype=float),
        x=np.empty((0,)),
        cost=math.nan,
        status="guess",
        success=False,
        iterations=0,
        solve_time_s=0.0,
    )


def fit(u: np.ndarray, horizon: int) -> np.ndarray:
    """A control sequence cut or padded (repeating the last control) to ``horizon`` steps."""
    u = np.asarray(u, dtype=float)
    if u.shape[0] >= horizon:
        return u[:horizon]
    return np.concatenate([u, np.repeat(u[-1:], horizon - u.shape[0], axis=0)])


def constant_starts(problem: Any, horizon: int) -> list[tuple[str, np.ndarray]]:
    """Constant control sequences at the :data:`LEVELS` of the box (bounded inputs only vary)."""
    u_min, u_max = problem.u_min, problem.u_max
    bounded = np.isfinite(u_min) & np.isfinite(u_max)
    centre = np.clip(np.zeros(problem.n_u), u_min, u_max)
    out = []
    for level in LEVELS:
        u = np.where(bounded, u_min + level * np.where(bounded, u_max - u_min, 0.0), centre)
        out.append((f"u={level:g}", np.tile(u, (horizon, 1))))
    return out


class MultistartSolver:
    """A certified solver that solves from the structured starts and keeps the best certified one.

    An ``exhaustive`` search (a nonconvex problem) tries every start; otherwise (a convex one,
    whose certified optimum is the optimum) the starts after the first are retries, tried until
    one is certified. ``random`` uniform draws follow the constant starts (bounded controls only).
    The returned solution's ``solve_time_s`` and ``iterations`` add up every start's, and its
    ``search`` says how it was found.
    """

    def __init__(self, solver: Any, problem: Any, starts: Starts) -> None:
        self.solver = solver
        self.problem = problem
        self.starts_spec = starts
        self.name = solver.name
        self._shooting = ShootingStarts(problem)

    def __getattr__(self, name: str) -> Any:  # exact, options, certifier, the backend's helpers
        if name in ("solver", "problem", "_shooting"):  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.solver, name)

    def starts(
        self, x0: np.ndarray, horizon: int, warm: Solution | None
    ) -> list[tuple[str, Solution | None]]:
        """The starts in the order they are tried; identical control sequences are tried once."""
        pb = self.problem
        first: list[tuple[str, Solution | None]] = [("warm", warm)] if warm is not None else []
        cold = np.clip(np.zeros((horizon, pb.n_u)), pb.u_min, pb.u_max)  # what the backends start from
        candidates = [("cold", cold), *constant_starts(pb, horizon)]
        spec = self.starts_spec
        if spec.random and np.all(np.isfinite(pb.u_min)) and np.all(np.isfinite(pb.u_max)):
            # any integer seed (a negative one too), the horizon and the point's bits
            rng = np.random.default_rng(
                [spec.seed % 2**64, horizon, *np.asarray(x0, dtype=float).view(np.uint64)]
            )
            size = (horizon, pb.n_u)
            candidates += [
                (f"random{j}", rng.uniform(pb.u_min, pb.u_max, size=size)) for j in range(spec.random)
            ]
        seen = [] if warm is None else [np.clip(fit(warm.u, horizon), pb.u_min, pb.u_max)]
        for name, u in candidates:
            if any(np.array_equal(u, s) for s in seen):
                continue
            seen.append(u)
            first.append((name, None if name == "cold" else guess(u)))
        return first

    def solve(self, x0: np.ndarray, ref: np.ndarray, horizon: int, warm: Solution | None = None) -> Solution:
        first = self.solver.solve(x0, ref, horizon, warm)  # checks the point and horizon first
        x0, ref = self.problem.check_point(x0, ref, horizon)  # the arrays, as the solver read them
        tried: list[tuple[str, Solution]] = []
        for name, start in self.starts(x0, horizon, warm):
            tried.append((name, first if not tried else self.solver.solve(x0, ref, horizon, start)))
            if not self.starts_spec.exhaustive and tried[-1][1].certified:
                return best_of(tried)
        if self.starts_spec.exhaustive:
            for name, u in _distinct(constant_starts(self.problem, horizon)):
                found, cost = self._shooting.solve(x0, ref, u)
                if cost >= _least(tried) - GAP_TOL * max(1.0, abs(cost)):
                    continue  # single shooting's own optimum is no better: polishing it cannot win
                tried.append((f"shooting {name}", self.solver.solve(x0, ref, horizon, guess(found))))
        return best_of(tried)


def _distinct(starts: list[tuple[str, np.ndarray]]) -> list[tuple[str, np.ndarray]]:
    """The starts with their repeats left out (an unbounded input has one level, not five)."""
    out: list[tuple[str, np.ndarray]] = []
    for name, u in starts:
        if not any(np.array_equal(u, seen) for _, seen in out):
            out.append((name, u))
    return out


def _least(tried: list[tuple[str, Solution]]) -> float:
    """The least certified cost so far (inf: none certified)."""
    return min((s.cost for _, s in tried if s.certified and np.isfinite(s.cost)), default=math.inf)


def best_of(tried: list[tuple[str, Solution]]) -> Solution:
    """The certified solution of least cost among ``tried`` (none certified: the first; costs
    within :data:`TIE_TOL` of each other: the earliest), with its :class:`Search`; time and
    iterations are the sum over every start."""
    certified = [(name, s) for name, s in tried if s.certified and np.isfinite(s.cost)]
    name, best = tried[0]
    if certified:  # the earliest start within TIE_TOL of the least cost: a tie is no new optimum
        least = min(s.cost for _, s in certified)
        name, best = next((n, s) for n, s in certified if s.cost <= least + TIE_TOL * max(1.0, abs(least)))
    first = tried[0][1]
    first_cost = first.cost if first.certified else math.nan
    gap = (first_cost - best.cost) / max(1.0, abs(best.cost)) if certified else math.nan
    return dataclasses.replace(
        best,
        solve_time_s=float(sum(s.solve_time_s for _, s in tried)),
        iterations=int(sum(max(s.iterations, 0) for _, s in tried)),
        search=Search(len(tried), name, float(gap), float(first_cost)),
    )


class ShootingStarts:
    """Starts from single shooting: ipopt over the controls alone, from a constant level.

    Multiple shooting from a constant sequence and its rollout and single shooting from the
    same controls take different Newton paths (the dynamics multipliers start at zero in one
    and are eliminated in the other), so they reach different basins; on cart-pole single
    shooting from the bounds or quarter levels finds optima the multiple-shooting starts miss.
    Its solution (certified or not) is only a start: the solver being used solves from it.
    """

    def __init__(self, problem: Any) -> None:
        self.problem = problem
        self._nlps: dict[int, Any] = {}

    def _nlp(self, horizon: int) -> Any:
        import casadi

        if horizon not in self._nlps:
            pb = self.problem
            u = casadi.SX.sym("u", pb.n_u, horizon)
            p = casadi.SX.sym("p", pb.n_x + horizon * pb.n_r)
            x, cost, h = p[: pb.n_x], 0, []
            for k in range(horizon):
                x = pb.casadi_step(x, u[:, k])
                r_k = p[pb.n_x + k * pb.n_r : pb.n_x + (k + 1) * pb.n_r]
                cost += pb.casadi_utility(x, r_k, u[:, k])
                if pb.n_h:
                    h.append(pb.casadi_constraints(x, u[:, k]))
            cost += pb.casadi_terminal(x, p[pb.n_x + (horizon - 1) * pb.n_r :])
            nlp = {"x": casadi.vec(u), "p": p, "f": cost, "g": casadi.vertcat(*h)}
            # only a start: the solver polishes it, so a loose tolerance (its basin is what counts)
            opts = {
                "print_time": False,
                "ipopt.print_level": 0,
                "ipopt.sb": "yes",
                "ipopt.max_iter": 100,
                "ipopt.tol": 1e-5,
            }
            self._nlps[horizon] = casadi.nlpsol(f"shooting_N{horizon}", "ipopt", nlp, opts)
        return self._nlps[horizon]

    def solve(self, x0: np.ndarray, ref: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        """Single shooting's controls from the start ``u (N, n_u)`` (its last iterate if it fails,
        clipped to the bounds) and its objective there (inf if a path constraint is broken by more
        than :data:`SHOOTING_FEASIBLE` or the objective is not finite): only used to skip a polish
        that cannot win, so ipopt's own value is enough."""
        pb = self.problem
        horizon = u.shape[0]
        fn = self._nlp(horizon)
        out = fn(
            x0=u.reshape(-1),
            p=np.concatenate([x0, np.asarray(ref)[:horizon].reshape(-1)]),
            lbx=np.tile(pb.u_min, horizon),
            ubx=np.tile(pb.u_max, horizon),
            lbg=-np.inf,
            ubg=0.0,
        )
        found = np.clip(np.reshape(np.array(out["x"]), (horizon, pb.n_u)), pb.u_min, pb.u_max)
        cost = float(out["f"])
        feasible = np.all(np.array(out["g"]) <= SHOOTING_FEASIBLE)
        return found, cost if feasible and np.isfinite(cost) else math.inf


@dataclasses.dataclass(frozen=True)
class Inconsistency:
    """A label beaten by a neighbouring horizon's: the ``source``-step solution cut (or extended by
    its last control) to ``horizon`` steps is feasible and costs ``bound < cost``, so the label
    ``cost`` is a local optimum only."""

    index: int
    horizon: int
    source: int
    cost: float
    bound: float
    u: np.ndarray

    @property
    def gap(self) -> float:
        return (self.cost - self.bound) / max(1.0, abs(self.bound))


def horizon_inconsistencies(
    problem: Any,
    x0: np.ndarray,
    ref: np.ndarray,
    u: dict[int, np.ndarray],
    cost: dict[int, np.ndarray],
    tol: float = GAP_TOL,
) -> list[Inconsistency]:
    """Every label (row ``k`` of horizon ``N``) that a neighbouring horizon's solution beats.

    For consecutive horizons ``N < M`` of the same point: ``V_N <= J_N(u^M_0..u^M_{N-1})`` and
    ``V_M <= J_M(u^N extended by its last control)``, each when that sequence meets the path
    constraints. ``x0 (S, n_x)``, ``ref (S, >= max N, n_r)``; ``u[N] (S, N, n_u)`` and ``cost[N]
    (S,)`` are the labels (NaN where a solve failed: never compared). A gap above ``tol``
    (relative, as :class:`Search`'s) counts.
    """
    from harness.solvers.certificate import TOLERANCES

    horizons = sorted(u)
    found = []
    for a, b in zip(horizons, horizons[1:], strict=False):
        for n, m in ((a, b), (b, a)):
            seq = np.clip(fit(np.moveaxis(u[m], -2, 0), n), problem.u_min, problem.u_max)
            seq = np.moveaxis(seq, 0, -2)
            with np.errstate(all="ignore"):
                x = problem.rollout(x0, seq)
                bound = problem.trajectory_cost(x, seq, ref[..., :n, :])
                h = problem.path_constraints(x, seq)
            feasible = np.all(h <= TOLERANCES["primal_infeasibility"], axis=(-2, -1))
            label = np.asarray(cost[n], dtype=float)
            better = feasible & np.isfinite(label) & np.isfinite(bound)
            better &= label - bound > tol * np.maximum(1.0, np.abs(bound))
            found += [
                Inconsistency(int(k), n, m, float(label[k]), float(bound[k]), seq[k])
                for k in np.flatnonzero(better)
            ]
    return sorted(found, key=lambda i: (i.index, i.horizon, i.source))
