"""``--checks falsify``: a search for the policy's worst case, beside random sampling on the same budget.

Open loop, for each N: CMA-ES (pycma) maximises the policy's error against the exact first control,
``e(x0, r) = max_j |pi^N_j(x0, r) - u0*^N_j(x0, r)| / (u_max_j - u_min_j)`` (normalised by the
problem's control bounds; the raw ``max_j |.|`` is reported too), over the sampler's domain: its x0
box and the ranged parameters of its reference family (``sine``: amplitude, period, phase, offset),
scaled to ``[0, 1]^d``. Families without parameters (``uniform``, ``file``) are searched over x0 only,
with one fixed reference drawn from the sampler (the section says so). Every candidate is solved
exactly with the run's MPC solver (cold start, one retry, as a dataset build does); a solve that is
not certified optimal is no counterexample: it gets the worst objective and is counted.

Why CMA-ES: the objective is a black box (an NLP solve inside), cheap in dimension (< 20) and
expensive per evaluation, which is CMA-ES's home ground; pycma is well kept, handles box bounds
itself (``BoundTransform``: every candidate asked for lies in the box), is seeded, and is rank
based, so the error's scale (1e-9 for an exact policy, 1e-1 for a broken one) does not matter.
Plain random restarts (a new uniform mean, the same population) when pycma stops or the best has
not improved for :data:`STALL_GENERATIONS` generations, until the budget is spent.

The baseline draws the same number of points from the sampler itself (``seed``, indices 0..B-1)
and reports its worst. Budgets: ``falsify_budget`` exact solves per N (and per arm), optionally
``falsify_seconds`` per N (0: no limit; the random arm then gets as many solves as the search used).

Closed loop (``falsify_loops`` > 0): CMA-ES over the x0 box maximises ``L_policy / L_mpc`` at the
largest ``--cycles`` c, ``--steps`` steps, the run's ``--reference`` and MPC solver, beside as many
sampled initial states.

The counterexamples (the worst of each arm per N, and the closed loop's worst x0) go to
``falsify_counterexamples.jsonl`` in the format ``build-dataset --points`` and ``verify
--initial-states-file`` read. Gate: the worst error of either arm per N ``<= max_worst_error``
(0, the default: off). With the gate off the
section is reported, not gated (:attr:`~harness.checks.base.Section.reported`): whatever error it
finds is neither a pass nor a failure; a non-finite policy output fails it all the same. The
closed-loop search is always reported, not gated.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from concurrent.futures import Executor
from typing import Any

import numpy as np

from harness.checks.base import Check, Context, Section, Threshold, VerifyError
from harness.checks.closed_loop import validate_closed_loop
from harness.io import write_atomic
from harness.parallel import cached_solver
from harness.policies.base import checked_controls
from harness.problems import Problem
from harness.report import pyplot, save_figure
from harness.sampling import FAMILIES, Sampler, _range, make_sampler
from harness.simulation import (
    closed_loop_cost,
    model_step,
    mpc_closed_loop,
    policy_controller,
    reference_values,
    simulate,
)

#: the most exact solves per N and arm, and closed loops per arm (each ``--steps`` MPC solves), a run takes
MAX_BUDGET, MAX_LOOPS = 100_000, 10_000
BUDGET = Threshold(
    "falsify_budget", 100, "falsify: exact solves per N for the search (and for random).", int, low=2,
    high=MAX_BUDGET,
)  # fmt: skip
SECONDS = Threshold("falsify_seconds", 0.0, "falsify: seconds per N for the search (0: no limit).", low=0)
LOOPS = Threshold(
    "falsify_loops", 0, "falsify: closed loops for the L_policy/L_mpc search (0: skip).", int, low=0,
    high=MAX_LOOPS,
)  # fmt: skip
MAX_WORST_ERROR = Threshold(
    "max_worst_error", 0.0,
    "falsify: largest allowed worst normalised error found, per N (0: off, reported, not gated).", low=0,
)  # fmt: skip
#: the file of counterexamples under ``--out``
POINTS_FILE = "falsify_counterexamples.jsonl"
#: CMA-ES's initial step size in the unit box, and the objective of a candidate that is no counterexample
SIGMA0 = 0.3
NO_COUNTEREXAMPLE = 1.0
#: a run whose best has not improved for this many generations restarts from a new random mean
STALL_GENERATIONS = 10


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """The sampler's domain as ``[0, 1]^d``: x0 dimensions of nonzero width, then ranged reference
    parameters (one per reference component); :meth:`decode` maps unit points to ``(x0, ref)``."""

    sampler: Sampler
    x0_dims: np.ndarray
    params: tuple[tuple[str, float, float, int], ...]  # (name, low, high, component)
    fixed_ref: np.ndarray | None  # families without parameters: one reference for every candidate

    @classmethod
    def of(cls, sampler: Sampler, seed: int) -> SearchSpace:
        low, high = sampler.x0_box
        family = sampler.reference.get("family", "sine")
        params, fixed = [], None
        if family in FAMILIES:
            for name, value in sampler._params().items():
                lo, hi = _range(value, f"reference.{name}")
                params += [(name, lo, hi, j) for j in range(sampler.problem.n_r) if hi > lo]
        else:
            fixed = sampler.sample(seed, [0])[1][0]
        return cls(sampler, np.nonzero(high > low)[0], tuple(params), fixed)

    @property
    def dim(self) -> int:
        return len(self.x0_dims) + len(self.params)

    @property
    def searches_reference(self) -> bool:
        return self.fixed_ref is None

    def decode(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """Unit points ``z (m, d)`` -> ``x0 (m, n_x)``, ``ref (m, n_ref, n_r)`` and each one's parameters."""
        s, pb = self.sampler, self.sampler.problem
        z = np.clip(np.atleast_2d(z), 0.0, 1.0)
        m, low, high = z.shape[0], *s.x0_box
        x0 = np.tile(low, (m, 1))
        x0[:, self.x0_dims] = low[self.x0_dims] + z[:, : len(self.x0_dims)] * (high - low)[self.x0_dims]
        if self.fixed_ref is not None:
            return x0, np.tile(self.fixed_ref, (m, 1, 1)), [{} for _ in range(m)]
        family = s.reference.get("family", "sine")
        values = {
            name: np.full((m, pb.n_r), _range(v, name)[0]) for name, v in s._params().items()
        }  # fixed ones stay at their value
        for k, (name, lo, hi, j) in enumerate(self.params):
            values[name][:, j] = lo + z[:, len(self.x0_dims) + k] * (hi - lo)
        t = np.arange(1, s.n_ref + 1)[None, :, None] * pb.dt
        ref = FAMILIES[family][0](t, **{k: v[:, None, :] for k, v in values.items()})
        named = [{f"{k}[{j}]" if pb.n_r > 1 else k: float(v[i, j]) for k, v in values.items()
                  for j in range(pb.n_r)} for i in range(m)]  # fmt: skip
        return x0, np.broadcast_to(ref, (m, s.n_ref, pb.n_r)).copy(), named


def solve_u0(
    problem_spec: dict[str, Any],
    solver: str,
    options: dict[str, Any],
    x0: np.ndarray,
    ref: np.ndarray,
    n: int,
) -> tuple[np.ndarray, bool]:
    """``u0*^N(x0, ref)`` and whether it is certified (a task for a worker; from a build's starts)."""
    sol = cached_solver(problem_spec, solver, options).solve(x0, ref, n)
    return np.asarray(sol.u[0], dtype=float), bool(sol.certified)


@dataclasses.dataclass
class Evaluator:
    """The open-loop objective at one N: solves on ``pool``, errors of ``policy``, every evaluation kept."""

    policy: Any
    problem: Problem
    solver: str
    options: dict[str, Any]
    pool: Executor
    n: int
    errors: list[float] = dataclasses.field(default_factory=list)
    raw: list[float] = dataclasses.field(default_factory=list)
    uncertified: int = 0
    nonfinite: int = 0

    def __call__(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Normalised errors ``(m,)`` (NaN: uncertified solve, no counterexample; inf: non-finite policy)."""
        pb, n = self.problem, self.n
        futures = [
            self.pool.submit(solve_u0, pb.spec, self.solver, self.options, x0[i], ref[i, :n], n)
            for i in range(len(x0))
        ]
        solved = [f.result() for f in futures]
        u_star = np.stack([u for u, _ in solved])
        certified = np.array([ok for _, ok in solved])
        u_pol = checked_controls(self.policy, x0, ref[:, :n], cycles=[n])[:, n - 1]
        raw = np.abs(u_pol - u_star)
        err = np.max(raw / (pb.u_max - pb.u_min), axis=-1)
        finite = np.all(np.isfinite(u_pol), axis=-1)
        err[~finite], raw[~finite] = math.inf, math.inf
        err[~certified], raw[~certified] = math.nan, math.nan
        self.uncertified += int(np.sum(~certified))
        self.nonfinite += int(np.sum(certified & ~finite))
        self.errors += err.tolist()
        self.raw += raw.max(axis=-1).tolist()
        return err


def running_worst(errors: list[float]) -> list[float]:
    """The worst error found after each evaluation (NaN, no counterexample, counts as 0)."""
    return np.maximum.accumulate(np.nan_to_num(np.asarray(errors, dtype=float), nan=0.0)).tolist()


def cma_search(
    objective: Callable[[np.ndarray], np.ndarray], dim: int, budget: int, seed: int, seconds: float = 0.0
) -> tuple[np.ndarray, list[int]]:
    """Maximise ``objective(z (m, d)) -> (m,)`` on ``[0, 1]^d`` with CMA-ES and random restarts.

    NaN values are no counterexample and rank last. Returns every point evaluated ``(B, d)`` in
    order and the evaluation count at which each restart began. ``seconds`` > 0 stops early.
    """
    import cma

    rng = np.random.default_rng([seed, 7])
    pad = max(0, 2 - dim)  # pycma needs two dimensions; a dummy one is ignored by the objective
    points, starts, start_s = [], [], time.perf_counter()

    def out_of_time() -> bool:  # one generation always runs
        return bool(points) and seconds > 0 and time.perf_counter() - start_s > seconds

    while len(points) < budget and not out_of_time():
        starts.append(len(points))
        opts = {"bounds": [0, 1], "BoundaryHandler": cma.BoundTransform, "verbose": -9,
                "seed": int(rng.integers(1, 2**31 - 1)), "maxfevals": budget - len(points)}  # fmt: skip
        es = cma.CMAEvolutionStrategy(rng.uniform(0, 1, dim + pad), SIGMA0, opts)
        best, stalled = -math.inf, 0
        while not es.stop() and len(points) < budget and stalled < STALL_GENERATIONS:
            if out_of_time():
                break
            asked = es.ask()[: budget - len(points)]
            z = np.clip(np.array(asked), 0.0, 1.0)
            values = np.asarray(objective(z[:, :dim]), dtype=float)
            points += list(z[:, :dim])
            if len(asked) < es.popsize:
                break  # the budget's last, partial generation: nothing left to tell
            f = np.where(np.isnan(values), NO_COUNTEREXAMPLE, -np.minimum(values, 1e300))
            es.tell(asked, f.tolist())
            stalled = 0 if -f.min() > best else stalled + 1
            best = max(best, -f.min())
    return np.array(points).reshape(-1, dim), starts


def _worst(errors: list[float]) -> int | None:
    finite_or_inf = np.nan_to_num(np.asarray(errors, dtype=float), nan=-1.0)
    return int(np.argmax(finite_or_inf)) if finite_or_inf.size and finite_or_inf.max() >= 0 else None


def _arm(
    ev: Evaluator, x0: np.ndarray, ref: np.ndarray, params: list[dict], elapsed: float
) -> dict[str, Any]:
    """One arm's record: its worst case (where, how large), its counts and its running worst."""
    k = _worst(ev.errors)
    return {
        "worst_error": ev.errors[k] if k is not None else math.nan,
        "worst_abs_error": ev.raw[k] if k is not None else math.nan,
        "worst_index": k,
        "worst_x0": x0[k].tolist() if k is not None else None,
        "worst_ref": ref[k].tolist() if k is not None else None,
        "worst_reference_params": params[k] if k is not None else None,
        "solves": len(ev.errors),
        "uncertified": ev.uncertified,
        "nonfinite_policy_outputs": ev.nonfinite,
        "seconds": elapsed,
        "running_worst": running_worst(ev.errors),
    }


def falsify_horizon(
    policy: Any,
    space: SearchSpace,
    n: int,
    budget: int,
    seed: int,
    solver: str,
    options: dict[str, Any],
    pool: Executor,
    seconds: float = 0.0,
) -> dict[str, Any]:
    """The search and the random baseline at one N, each with (at most) ``budget`` exact solves."""
    pb = space.sampler.problem
    search = Evaluator(policy, pb, solver, options, pool, n)
    decoded: list[tuple[np.ndarray, np.ndarray, list[dict]]] = []

    def objective(z: np.ndarray) -> np.ndarray:
        x0, ref, params = space.decode(z)
        decoded.append((x0, ref, params))
        return search(x0, ref)

    t0 = time.perf_counter()
    _, starts = cma_search(objective, space.dim, budget, seed * 1000 + n, seconds)
    search_s = time.perf_counter() - t0
    x0s = np.concatenate([d[0] for d in decoded])
    refs = np.concatenate([d[1] for d in decoded])
    params = [p for d in decoded for p in d[2]]
    rand = Evaluator(policy, pb, solver, options, pool, n)
    t0 = time.perf_counter()
    rx0, rref = space.sampler.sample(seed, range(len(search.errors)))
    rand(rx0, rref)
    random_s = time.perf_counter() - t0
    return {
        "N": n,
        "search": {
            **_arm(search, x0s, refs, params, search_s),
            "restarts": len(starts),
            "restart_at": starts,
        },
        "random": _arm(rand, rx0, rref, [{"sample": i} for i in range(len(rx0))], random_s),
    }


def default_horizons(problem: Problem, max_cycles: int) -> list[int]:
    """Without a dataset (or ``--horizons``): 1, N_max // 2 and N_max, within the policy's reach."""
    n_max = min(problem.N_max, max_cycles)
    return sorted({1, max(1, n_max // 2), n_max})


def closed_loop_search(ctx: Context, loops: int, seed: int) -> dict[str, Any]:
    """CMA-ES over the x0 box maximising ``L_policy / L_mpc`` at the largest c, beside sampled states."""
    pb, s = ctx.problem, ctx.settings
    c, steps = max(ctx.cycles), s.steps
    r = reference_values(ctx.reference, pb.dt, steps + c + 1)
    low, high = make_sampler(pb, None, 1).x0_box
    record: dict[str, list] = {"x0": [], "ratio": [], "L_policy": [], "L_mpc": [], "mpc_failed": []}

    def ratios(x0: np.ndarray, into: dict[str, list]) -> np.ndarray:
        futures = [ctx.pool.submit(mpc_closed_loop, pb.spec, "model", s.mpc_solver, dict(s.mpc_options),
                                   x, r, steps, c) for x in x0]  # fmt: skip
        runs = [f.result() for f in futures]
        lm = closed_loop_cost(pb, np.stack([m.x for m in runs]), np.stack([m.u for m in runs]), r)
        run = simulate(policy_controller(ctx.policy), model_step(pb), x0, r, steps, c)
        lp = closed_loop_cost(pb, run.x, run.u, r)
        ratio = np.where(lm > 0, lp / np.maximum(lm, 1e-300), np.nan)
        ratio[~np.isfinite(lp)] = math.inf
        for key, value in (("x0", x0.tolist()), ("ratio", ratio.tolist()), ("L_policy", lp.tolist()),
                           ("L_mpc", lm.tolist()), ("mpc_failed", [m.failures for m in runs])):  # fmt: skip
            into[key] += value
        return ratio

    t0 = time.perf_counter()
    cma_search(lambda z: ratios(low + z * (high - low), record), pb.n_x, loops, seed)
    search_s = time.perf_counter() - t0
    rand: dict[str, list] = {k: [] for k in record}
    t0 = time.perf_counter()
    ratios(make_sampler(pb, None, 1).sample(seed, range(len(record["ratio"])))[0], rand)
    random_s = time.perf_counter() - t0

    def arm(rec: dict[str, list], seconds: float) -> dict[str, Any]:
        k = _worst(rec["ratio"])
        return {
            "worst_ratio": rec["ratio"][k] if k is not None else math.nan,
            "worst_x0": rec["x0"][k] if k is not None else None,
            "L_policy": rec["L_policy"][k] if k is not None else math.nan,
            "L_mpc": rec["L_mpc"][k] if k is not None else math.nan,
            "loops": len(rec["ratio"]),
            "mpc_failed_solves": int(sum(rec["mpc_failed"])),
            "seconds": seconds,
            "running_worst": running_worst(rec["ratio"]),
        }

    return {"c": c, "steps": steps, "search": arm(record, search_s), "random": arm(rand, random_s)}


def row_passed(found: dict[str, Any], rnd: dict[str, Any], gate: float) -> bool | None:
    """One N's verdict: the worst certified error of either arm (a random sample the search missed
    is a counterexample too) within ``gate``; a NaN fails (NaN <= gate is false), and so does a
    non-finite policy output, gated or not; with the gate off (0) None: reported, not gated."""
    finite = found["nonfinite_policy_outputs"] == 0 and rnd["nonfinite_policy_outputs"] == 0
    if not gate:
        return None if finite else False
    worst = float(np.max([found["worst_error"], rnd["worst_error"]]))  # NaN if either is
    return bool(finite and worst <= gate)


def write_points(
    path: Any, rows: list[dict[str, Any]], closed: dict[str, Any] | None, ref: np.ndarray
) -> None:
    """The counterexamples as points (``x0``, ``ref``, ``id``, what was found there); the closed loop's
    worst x0 gets the first row's reference (``verify --initial-states-file`` reads ``x0`` only)."""
    lines = [
        {"id": f"falsify-N{row['N']}{suffix}", "horizon": row["N"], "x0": row[arm]["worst_x0"],
         "ref": row[arm]["worst_ref"], "error": row[arm]["worst_error"]}
        for row in rows for arm, suffix in (("search", ""), ("random", "-random"))
        if row[arm]["worst_x0"] is not None
    ]  # fmt: skip
    if closed is not None and closed["search"]["worst_x0"] is not None:
        lines.append({"id": f"falsify-closed-loop-c{closed['c']}", "x0": closed["search"]["worst_x0"],
                      "ref": ref.tolist(), "ratio": closed["search"]["worst_ratio"]})  # fmt: skip
    finite = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in line.items()}
              for line in lines]  # fmt: skip
    write_atomic(path, "".join(json.dumps(line, allow_nan=False) + "\n" for line in finite).encode())


class FalsifyCheck(Check):
    """Only on request (``--checks falsify``): a budget of exact solves per N, searched adversarially."""

    name = "falsify"
    needs = frozenset({"solver"})
    thresholds = (BUDGET, SECONDS, LOOPS, MAX_WORST_ERROR)

    def validate(self, ctx: Context) -> None:
        t = ctx.thresholds
        if t["falsify_loops"] == 1:
            raise VerifyError("threshold falsify_loops must be 0 (skip) or >= 2 closed loops")
        too_long = [n for n in self.horizons(ctx) if n > ctx.policy.max_cycles]
        if too_long:
            raise VerifyError(f"policy {ctx.policy.name} answers for at most {ctx.policy.max_cycles} cycles, "
                              f"falsify asked N = {too_long}")  # fmt: skip
        validate_closed_loop(ctx)

    @staticmethod
    def horizons(ctx: Context) -> list[int]:
        return list(ctx.horizons) or default_horizons(ctx.problem, ctx.policy.max_cycles)

    @staticmethod
    def sampler(ctx: Context, n_ref: int) -> Sampler:
        """The dataset's own sampler when it was sampled (not built from points), else the problem's."""
        return make_sampler(ctx.problem, ctx.dataset_sampler, n_ref)

    def run(self, ctx: Context) -> Section:
        t, s = ctx.thresholds, ctx.settings
        horizons = self.horizons(ctx)
        gate = t["max_worst_error"]
        sampler = self.sampler(ctx, max(ctx.problem.N_max, *horizons))
        space = SearchSpace.of(sampler, s.seed)
        rows = [
            falsify_horizon(ctx.policy, space, n, t["falsify_budget"], s.seed, s.mpc_solver,
                            dict(s.mpc_options), ctx.pool, t["falsify_seconds"])
            for n in horizons
        ]  # fmt: skip
        closed = closed_loop_search(ctx, t["falsify_loops"], s.seed) if t["falsify_loops"] else None
        write_points(ctx.out / POINTS_FILE, rows, closed, sampler.sample(s.seed, [0])[1][0])
        summary = []
        for row in rows:
            found, rnd = row["search"], row["random"]
            row["passed"] = row_passed(found, rnd, gate)
            summary.append({
                "N": row["N"], "worst_found": found["worst_error"], "worst_random": rnd["worst_error"],
                "found/random": found["worst_error"] / rnd["worst_error"] if rnd["worst_error"] > 0 else None,
                "abs_found": found["worst_abs_error"], "solves": found["solves"],
                "uncertified": f"{found['uncertified']}/{rnd['uncertified']}",
                "where_x0": [round(v, 4) for v in found["worst_x0"]] if found["worst_x0"] else None,
                "threshold": gate or None, "passed": row["passed"],
            })  # fmt: skip
        if closed is not None:
            summary.append({
                "N": f"closed loop c={closed['c']}", "worst_found": closed["search"]["worst_ratio"],
                "worst_random": closed["random"]["worst_ratio"], "solves": closed["search"]["loops"],
                "where_x0": [round(v, 4) for v in closed["search"]["worst_x0"] or []], "passed": None,
            })  # fmt: skip
        off = "max_worst_error is 0 (off): the worst errors found are shown, not judged (set it to gate them)"
        return Section(
            passed=all(row["passed"] is not False for row in rows),
            summary=summary,
            reported=None if gate else off,
            details={
                "optimiser": "CMA-ES (pycma), bounds [0, 1] by BoundTransform, random restarts",
                "sigma0": SIGMA0,
                "search_dims": {
                    "x0": [ctx.problem.state_names[i] for i in space.x0_dims]
                    if ctx.problem.state_names
                    else space.x0_dims.tolist(),
                    "reference": [p[0] for p in space.params],
                },  # fmt: skip
                "searches_reference": space.searches_reference,
                "sampler": sampler.spec,
                "budget": t["falsify_budget"],
                "seconds": t["falsify_seconds"],
                "max_worst_error": gate,
                "mpc_solver": s.mpc_solver,
                "points_file": POINTS_FILE,
                "horizons": rows,
                "closed_loop": closed,
            },
        )

    def figures(self, section: Section, ctx: Context) -> list[str]:
        """Worst error found against solves, search vs random, one panel per N (and the closed loop)."""
        d = section.details
        panels = [
            (f"N = {r['N']}", r["search"], r["random"], "worst normalised error") for r in d["horizons"]
        ]
        if d["closed_loop"] is not None:
            c = d["closed_loop"]
            panels.append((f"closed loop, c = {c['c']}", c["search"], c["random"], "worst L_policy / L_mpc"))
        plt = pyplot()
        fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.2), squeeze=False)
        for ax, (title, found, rnd, ylabel) in zip(axes[0], panels, strict=True):
            for arm, label in ((found, "CMA-ES search"), (rnd, "random samples")):
                y = np.asarray(arm["running_worst"], dtype=float)
                ax.plot(
                    np.arange(1, y.size + 1), np.maximum(y, 1e-16) if "error" in ylabel else y, label=label
                )
            if "error" in ylabel:  # errors span decades (1e-9 exact, 1e-1 broken); a cost ratio is near 1
                ax.set_yscale("log")
                if d["max_worst_error"]:
                    ax.axhline(d["max_worst_error"], color="k", ls="--", lw=0.8, label="threshold")
            ax.set_xlabel("evaluations (exact solves or closed loops)")
            ax.set_ylabel(ylabel)
            ax.set_title(title, fontsize=9)
            ax.legend(fontsize=7)
        fig.tight_layout()
        return [save_figure(fig, ctx.out / "falsify.png", 110)]

    def describe(self, section: Section, ctx: Context) -> str:
        d = section.details
        ref = (f"reference parameters {', '.join(d['search_dims']['reference'])}" if d["searches_reference"]
               else "x0 only (the reference family has no parameters: one sampled reference)")  # fmt: skip
        gate = (
            f"max(worst_found, worst_random) <= {d['max_worst_error']:g} per N"
            if d["max_worst_error"]
            else "off (max_worst_error 0): reported, not gated, whatever it found"
        )
        return (
            f"CMA-ES with random restarts maximises max_j |pi^N_j - u0*^N_j| / (u_max_j - u_min_j) over the "
            f"sampler's x0 box and {ref}, {d['budget']} exact {d['mpc_solver']} solves per N (uncertified "
            "solves are no counterexample: counted as search/random); worst_random is the worst of as "
            "many sampler draws; abs_found is unnormalised. Gate: "
            f"{gate}; a non-finite policy output fails, gated or not; the closed-loop search is "
            f"reported, not gated. Counterexamples: {d['points_file']} (build-dataset --points, verify "
            "--initial-states-file)."
        )
