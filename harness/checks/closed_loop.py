"""Closed-loop cost ``L`` of a policy against exact receding-horizon MPC, on the nominal model.

From each initial state the controller runs ``steps`` steps on a plant (:mod:`harness.simulation`
holds the conventions: at step k it sees ``r_{k+1..k+c}``, ``r_i = r(i dt)``). The cost is the
model's ``L = sum_{i=1..steps} l(x_i, r_i, u_{i-1})``. The policy runs vectorised over initial
states; MPC at ``N = c`` (warm-started, on the nominal model) runs one task per (initial state,
c) on the run's executor. :mod:`harness.checks.plant` runs the same on mismatched plants.

L is positive and skewed: its intervals are bootstrap BCa (:func:`harness.stats.bootstrap_ci`, a
lognormal fallback below 10 states), never a Student-t interval that can cross zero, and the ratio
of the means has a paired bootstrap interval. Per initial state ``|L_policy/L_mpc - 1| > cost_eps``
is counted, with its Clopper-Pearson upper bound (reported, not gated).

The gate's direction is a threshold of its own, ``cost_gate``: ``two-sided`` (the default) fails a
policy far *cheaper* than exact MPC as well as one far costlier, since neither approximates MPC;
``worse-only`` fails only a costlier one. ``python -m harness.checks.closed_loop DIR...`` redraws
the cost figures of finished reports from their ``report.json`` alone.
"""

from __future__ import annotations

import dataclasses
import io
import sys
import time
from collections.abc import Callable
from concurrent.futures import Executor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from harness.checks.base import Check, Context, Section, Threshold, VerifyError
from harness.io import read_json, write_atomic
from harness.mpc_cache import Runs, closed_loop_spec
from harness.plants import Plant, parse_plant
from harness.problems import Problem
from harness.progress import bar
from harness.report import plot_tracking, pyplot, save_figure
from harness.simulation import (
    MPCRun,
    closed_loop_cost,
    mpc_closed_loop,
    policy_controller,
    reference_values,
    simulate,
)
from harness.stats import (
    GUARANTEE_DELTA,
    bootstrap_ci,
    certificate_text,
    certify,
    exceedance,
    guarantee_description,
    interval_text,
    ratio_ci,
)

MAX_COST_RATIO = Threshold("max_cost_ratio", 0.05, "Largest |L_policy/L_mpc - 1| in closed loop.", low=0)
COST_FROM = Threshold(
    "cost_from_cycles", 7, "L is gated for c >= this.", type=int, aliases=("--cost-from",), low=1
)
COST_EPS = Threshold(
    "cost_eps",
    0.05,
    "Certificate tolerance on |L_policy/L_mpc - 1| per initial state.",
    low=0,
    exclusive=True,
)
COST_GATES = ("two-sided", "worse-only")
COST_GATE = Threshold(
    "cost_gate",
    "two-sided",
    "Direction of the L gate: two-sided (|L_policy/L_mpc - 1| <= max_cost_ratio; a policy far cheaper "
    "than MPC fails too) or worse-only (L_policy/L_mpc - 1 <= max_cost_ratio).",
    type=str,
    choices=COST_GATES,
)
#: cycle counts shown in the tracking figure (the paper's c = 5, 7, ..., 15), when present
TRACKING_CYCLES = (5, 7, 9, 11, 13, 15)


def policy_runs(
    policy: Any, plant: Plant, x0: np.ndarray, r: np.ndarray, steps: int, cycles: list[int], progress: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The policy at every c: states ``(C, K, steps+1, n_x)`` and controls ``(C, K, steps, n_u)``."""
    runs = [
        simulate(policy_controller(policy), plant.step, x0, r, steps, c)
        for c in bar(cycles, desc=f"policy closed loop ({plant.spec})", unit="c", progress=progress)
    ]
    return np.stack([run.x for run in runs]), np.stack([run.u for run in runs])


def mpc_runs(
    problem: Problem,
    plant_spec: str,
    x0: np.ndarray,
    r: np.ndarray,
    steps: int,
    cycles: list[int],
    solver: str,
    options: dict[str, Any],
    pool: Executor,
    progress: bool,
    on_cycle: Callable[[int, Runs], None] = lambda c, runs: None,
) -> dict[int, Runs]:
    """Exact MPC at N = c from every state, per c; each c goes to ``on_cycle`` as soon as its last
    state is done (so a cache keeps what a killed run finished)."""
    k_states = x0.shape[0]
    done: dict[int, list[MPCRun | None]] = {c: [None] * k_states for c in cycles}
    futures = {
        pool.submit(mpc_closed_loop, problem.spec, plant_spec, solver, options, x0[j], r, steps, c): (c, j)
        for c in sorted(cycles, reverse=True)  # longest horizons first: less idle tail
        for j in range(k_states)
    }
    shown = bar(
        as_completed(futures),
        total=len(futures),
        desc=f"MPC closed loop ({plant_spec})",
        unit="run",
        progress=progress,
    )
    out = {}
    for future in shown:
        c, j = futures[future]
        done[c][j] = future.result()
        if all(run is not None for run in done[c]):
            out[c] = stack_runs(problem, done.pop(c), r)
            on_cycle(c, out[c])
    return out


def stack_runs(problem: Problem, runs: list[MPCRun], r: np.ndarray) -> Runs:
    """One c's closed loops from every state, with L on the nominal model (as the checks compute it)."""
    x, u = np.stack([m.x for m in runs]), np.stack([m.u for m in runs])
    return Runs(
        x, u, closed_loop_cost(problem, x, u, r), np.array([m.failures for m in runs]),
        [m.verdicts for m in runs], seconds=float(sum(m.seconds for m in runs)),
    )  # fmt: skip


def mpc_loops(
    ctx: Context, plant_spec: str, r: np.ndarray, cycles: list[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact MPC from ``ctx.x0`` at every asked c: states, controls and failed solves, stacked over c.

    Each (plant, c) is taken from this run's :attr:`~Context.mpc_closed_loops` if a check already
    has it, else from the persistent cache (:mod:`harness.mpc_cache`) if an identical
    closed loop was stored, else solved (by :func:`mpc_runs`) and stored in both.
    """
    s, store, cache, pb = ctx.settings, ctx.mpc_closed_loops, ctx.mpc_cache, ctx.problem
    x0 = np.asarray(ctx.x0, dtype=float)
    options = dict(s.mpc_options)
    spec = closed_loop_spec(pb.spec, plant_spec, x0, ctx.reference_text, s.steps, s.mpc_solver, options)

    def window(c: int) -> np.ndarray:
        return r[: s.steps + c]  # what MPC at N = c sees over the run

    todo = []
    for c in (c for c in cycles if (plant_spec, c) not in store):
        runs = cache.load(spec, c, window(c), pb.n_x, pb.n_u)
        if runs is None:
            todo.append(c)
        else:
            store[plant_spec, c] = dataclasses.replace(runs, source=f"cache {cache.entry(spec)}")

    def keep(c: int, runs: Runs) -> None:
        store[plant_spec, c] = runs
        cache.save(spec, c, window(c), runs)

    if todo:
        mpc_runs(pb, plant_spec, x0, r, s.steps, todo, s.mpc_solver, options, ctx.pool, ctx.progress, keep)
    picked = [store[plant_spec, c] for c in cycles]
    return tuple(np.stack([getattr(p, part) for p in picked]) for part in ("x", "u", "failures"))


def mpc_sources(
    ctx: Context, plant_spec: str, cycles: list[int], earlier: dict[int, bool] | None = None
) -> dict[str, list[int]]:
    """Where each c's MPC loops came from: solved, the cache, or (``earlier[c]``) an earlier check."""
    found: dict[str, list[int]] = {}
    for c in cycles:
        source = ctx.mpc_closed_loops[plant_spec, c].source
        found.setdefault("reused from an earlier check" if (earlier or {}).get(c) else source, []).append(c)
    return found


def sources_text(sources: dict[str, list[int]]) -> str:
    return "; ".join(f"{source} (c = {', '.join(map(str, cs))})" for source, cs in sources.items())


def within_gate(deviation: float, limit: float, gate: str) -> bool:
    """The L gate on ``L_policy/L_mpc - 1`` (NaN never passes): both directions, or only a costlier
    policy (``worse-only``)."""
    if gate not in COST_GATES:
        raise ValueError(f"cost_gate must be one of {', '.join(COST_GATES)}, got {gate!r}")
    return abs(deviation) <= limit if gate == "two-sided" else deviation <= limit


def closed_loop_section(ctx: Context, plant_spec: str, name: str) -> Section:
    """L of policy and MPC per cycle count on one plant; passes when ``L_policy/L_mpc - 1`` (ratio of
    the means) is within ``max_cost_ratio`` in the ``cost_gate`` direction for every c >=
    ``cost_from_cycles``.

    Trajectories go to ``OUT/{name}_trajectories.npz``; ``figures`` reads them back from the section.
    """
    problem, cycles, steps, s = ctx.problem, ctx.cycles, ctx.settings.steps, ctx.settings
    max_ratio, from_cycles = ctx.thresholds["max_cost_ratio"], ctx.thresholds["cost_from_cycles"]
    gate = ctx.thresholds[COST_GATE.name]
    eps, delta, guarantee = ctx.thresholds["cost_eps"], ctx.thresholds["guarantee_delta"], s.guarantee
    plant = parse_plant(plant_spec, problem)
    r = reference_values(ctx.reference, problem.dt, steps + max(cycles) + 1)
    x0 = np.asarray(ctx.x0, dtype=float)
    start = time.perf_counter()
    x_pol, u_pol = policy_runs(ctx.policy, plant, x0, r, steps, cycles, ctx.progress)
    policy_s = time.perf_counter() - start
    start = time.perf_counter()
    x_mpc, u_mpc, failures = mpc_loops(ctx, plant_spec, r, cycles)
    mpc_s = time.perf_counter() - start
    rows = []
    for i, c in enumerate(cycles):
        lp = closed_loop_cost(problem, x_pol[i], u_pol[i], r)
        lm = closed_loop_cost(problem, x_mpc[i], u_mpc[i], r)
        p_ci, m_ci = bootstrap_ci(lp, seed=s.seed), bootstrap_ci(lm, seed=s.seed)
        p_mean, m_mean = p_ci["estimate"], m_ci["estimate"]
        ratio = p_mean / m_mean if m_mean > 0 else float("nan")
        per_state = np.abs(lp / np.where(lm > 0, lm, np.nan) - 1.0)  # NaN (L_mpc <= 0) counts as exceeding
        gated = c >= from_cycles
        ok = bool(np.all(np.isfinite(lp))) and (not gated or within_gate(ratio - 1.0, max_ratio, gate))
        rows.append(
            {
                "c": c,
                "L_policy_mean": p_mean,
                "L_policy_ci": [p_ci["low"], p_ci["high"]],
                "L_mpc_mean": m_mean,
                "L_mpc_ci": [m_ci["low"], m_ci["high"]],
                "ci_method": {"policy": p_ci["method"], "mpc": m_ci["method"]},
                "n": int(lp.size),
                "ratio": ratio,
                "ratio_ci": ratio_ci(lp, lm, seed=s.seed),
                "cost_exceedance": exceedance(per_state, eps, delta),
                "guarantee": certify(per_state, guarantee) if guarantee is not None else None,
                "L_policy_median": float(np.median(lp)),
                "L_mpc_median": float(np.median(lm)),
                "L_policy_max_rel_diff": float(np.max(np.abs(lp - lm) / np.maximum(lm, 1e-300))),
                "mpc_failed_solves": int(failures[i].sum()),
                "threshold": max_ratio if gated else None,
                "passed": ok,
            }
        )
    trajectories = f"{name}_trajectories.npz"
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        cycles=np.asarray(cycles), t=np.arange(steps + 1) * problem.dt, r=r[: steps + 1], x0=x0,
        x_policy=x_pol.astype(np.float32), u_policy=u_pol.astype(np.float32),
        x_mpc=x_mpc.astype(np.float32), u_mpc=u_mpc.astype(np.float32),
    )  # fmt: skip
    write_atomic(ctx.out / trajectories, buffer.getvalue())
    return Section(
        passed=all(row["passed"] for row in rows),
        summary=[closed_loop_row(row) for row in rows],
        details={
            "plant": plant_spec,
            "steps": steps,
            "initial_states": x0.tolist(),
            "mpc_solver": s.mpc_solver,
            "max_cost_ratio": max_ratio,
            "from_cycles": from_cycles,
            "cost_gate": gate,
            "cost_eps": eps,
            "guarantee_delta": delta,
            "guarantee": dataclasses.asdict(guarantee) if guarantee is not None else None,
            "wall_time_s": {"policy": policy_s, "mpc": mpc_s},
            "mpc_source": mpc_sources(ctx, plant_spec, cycles),
            "trajectories": trajectories,
            "cycles": rows,
        },
    )


def closed_loop_row(row: dict[str, Any]) -> dict[str, Any]:
    """One table row per c: the means, their intervals with n, the ratio's, the certificate; ``passed``
    None ("-") for a c below the gate that passed (reported, not gated)."""

    def ci(who: str) -> str:
        low, high = row[f"L_{who}_ci"]
        return interval_text({"low": low, "high": high, "n": row["n"], "method": row["ci_method"][who]})

    ex = row["cost_exceedance"]
    out = {
        "c": row["c"],
        "L_policy": row["L_policy_mean"],
        "L_policy_95ci": ci("policy"),
        "L_mpc": row["L_mpc_mean"],
        "L_mpc_95ci": ci("mpc"),
        "ratio": row["ratio"],
        "ratio_95ci": interval_text(row["ratio_ci"]),
        "median_ratio": row["L_policy_median"] / row["L_mpc_median"],
        f"P(|L/L*-1|>{ex['eps']:g})": f"{ex['share']:.3g} (ub {ex['upper']:.3g}, n={ex['n']})",
        "mpc_failed": row["mpc_failed_solves"],
    }
    if row["guarantee"] is not None:
        out["guarantee"] = certificate_text(row["guarantee"])
    return {**out, "passed": None if row["threshold"] is None and row["passed"] else row["passed"]}


def closed_loop_figures(section: Section, ctx: Context, name: str) -> list[str]:
    """L and L_policy/L_mpc against c (:func:`cost_figure`) and tracking of the first initial state."""
    d = section.details
    cycles = [row["c"] for row in d["cycles"]]
    saved = np.load(ctx.out / d["trajectories"])
    shown = [c for c in cycles if c in TRACKING_CYCLES] or [max(cycles)]
    tracking = {
        c: {
            f"{q}_{who}": saved[f"{'x' if q == 'y' else 'u'}_{who}"][cycles.index(c), 0, :, 0]
            for q in ("y", "u")
            for who in ("policy", "mpc")
        }
        for c in shown
    }
    return [
        cost_figure(ctx.out / f"{name}_cost.png", d, f"policy {ctx.policy.name}"),
        plot_tracking(ctx.out / f"{name}_tracking.png", saved["t"], saved["r"][:, 0], tracking),
    ]


def _floats(values: list[Any]) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def cost_figure(path: Path, d: dict[str, Any], policy_label: str) -> str:
    """Two panels from a section's rows alone: L of policy and MPC per c on a log axis (L spans orders
    of magnitude over c, a linear axis flattens every c where the two must be compared), and
    L_policy/L_mpc per c with its paired interval and the gate. An interval the rows lack (an older
    report) is not drawn, nor a lower edge <= 0 (a Student-t interval of an older report)."""
    rows, cycles = d["cycles"], [row["c"] for row in d["cycles"]]
    plt = pyplot()
    fig, (top, bottom) = plt.subplots(
        2, 1, figsize=(6, 5.6), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    for label, who in ((policy_label, "policy"), (f"MPC {d['mpc_solver']}, N = c", "mpc")):
        (line,) = top.plot(
            cycles, _floats([row[f"L_{who}_mean"] for row in rows]), marker="o", ms=3, label=label
        )
        lo = _floats([row[f"L_{who}_ci"][0] for row in rows])
        hi = _floats([row[f"L_{who}_ci"][1] for row in rows])
        top.fill_between(cycles, np.where(lo > 0, lo, np.nan), hi, color=line.get_color(), alpha=0.25, lw=0)
    methods = sorted({m for row in rows for m in (row.get("ci_method") or {}).values()})
    top.set_yscale("log")
    top.set(
        ylabel=f"L over {d['steps']} steps",
        title=f"Closed-loop cost, plant {d['plant']}\nmean, 95% interval "
        f"({', '.join(methods) or 'as recorded'}), n = {len(d['initial_states'])}",
    )
    ratio = _floats([row["ratio"] for row in rows])
    ci = [row.get("ratio_ci") or {} for row in rows]
    lo, hi = _floats([c.get("low") for c in ci]), _floats([c.get("high") for c in ci])
    shown = "paired 95% interval" if np.any(np.isfinite(lo)) else "no interval in this report"
    (line,) = bottom.plot(cycles, ratio, marker="o", ms=3, color="k", label=f"ratio of the means ({shown})")
    bottom.fill_between(cycles, np.where(lo > 0, lo, np.nan), hi, color="k", alpha=0.2, lw=0)
    bottom.axhline(1.0, color="k", lw=0.8)
    gated = [c for c in cycles if c >= d["from_cycles"]]
    m, gate = d["max_cost_ratio"], d.get("cost_gate", "two-sided")  # older reports: gated two-sided
    if gated:
        span = (min(gated) - 0.5, max(gated) + 0.5)
        label = f"gate {gate}, c >= {d['from_cycles']}"
        if gate == "two-sided":
            bottom.fill_between(span, 1 - m, 1 + m, color="tab:green", alpha=0.2, lw=0, label=label)
        else:
            bottom.hlines(1 + m, *span, color="tab:green", ls="--", label=label)
    bottom.set_yscale("log")
    from matplotlib import ticker  # ratios within a decade: plain 0.5, 1, 2 ticks, not 5 x 10^-1

    bottom.yaxis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    bottom.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    bottom.yaxis.set_minor_formatter(ticker.NullFormatter())
    bottom.set(xlabel="cycles c (MPC horizon N = c)", ylabel="L_policy / L_mpc")
    for ax in (top, bottom):
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, 110)


def redraw_cost_figures(report_dir: Path) -> list[Path]:
    """The cost figures of a finished verify report (closed_loop and each plant), from its
    ``report.json`` alone: the trajectories are not needed, so a committed report can be redrawn."""
    report = read_json(Path(report_dir) / "report.json")
    label, checks = f"policy {report['header']['policy']}", report["checks"]
    sections = [("closed_loop", checks["closed_loop"])] if "closed_loop" in checks else []
    plants = (checks.get("plant") or {}).get("plants") or {}
    sections += [(f"plant{k}", sub) for k, sub in enumerate(plants.values(), start=1)]
    return [
        Path(report_dir) / cost_figure(Path(report_dir) / f"{name}_cost.png", d, label)
        for name, d in sections
    ]


def closed_loop_description(section: Section) -> str:
    d = section.details
    if d["cost_gate"] == "two-sided":
        gate = (
            f"|mean L_policy / mean L_mpc - 1| <= {d['max_cost_ratio']:g} for c >= {d['from_cycles']} "
            "(cost_gate two-sided: a policy far cheaper than MPC does not approximate it and fails too)"
        )
    else:
        gate = (
            f"mean L_policy / mean L_mpc - 1 <= {d['max_cost_ratio']:g} for c >= {d['from_cycles']} "
            "(cost_gate worse-only: a policy cheaper than MPC passes however far below it is)"
        )
    return (
        f"{len(d['initial_states'])} initial states, {d['steps']} steps, plant {d['plant']!r}, MPC "
        f"{d['mpc_solver']} on the nominal model (warm-started). Passes when {gate}; median_ratio is "
        "reported, not gated: one lost initial state dominates a mean. Intervals: BCa bootstrap of the mean "
        "over the n initial states (below 10 states Cox's lognormal interval, named in the cell), ratio_95ci "
        f"a paired bootstrap of the ratio of means (n/a below 10 states). P(|L/L*-1|>{d['cost_eps']:g}): "
        "share of initial states whose own ratio is off by more than cost_eps, and its one-sided "
        f"Clopper-Pearson upper bound at confidence {1 - d['guarantee_delta']:g}; reported, not gated. Wall "
        f"time: policy {d['wall_time_s']['policy']:.1f} s, MPC {d['wall_time_s']['mpc']:.1f} s. Tracking "
        "figure: first initial state." + guarantee_description(d["guarantee"])
    )


def cycles_not_gated(section: Section) -> str:
    """Why a closed-loop section (or the plant check's, whose plants share the cycles) judged no c."""
    d = section.details
    d = d if "cycles" in d else next(iter(d["plants"].values())).details
    return (
        f"L is gated for c >= {d['from_cycles']} (cost_from_cycles) and this run's cycles are "
        f"{', '.join(str(row['c']) for row in d['cycles'])}; lower --cost-from-cycles or add --cycles"
    )


def validate_closed_loop(ctx: Context) -> None:
    """The MPC solver and its options must build for the problem before any run starts."""
    from harness.solvers import SolverError, get_solver

    try:
        get_solver(ctx.settings.mpc_solver, ctx.problem, dict(ctx.settings.mpc_options))
    except SolverError as err:
        raise VerifyError(str(err)) from None


class ClosedLoopCheck(Check):
    name = "closed_loop"
    needs = frozenset({"closed_loop", "solver"})
    thresholds = (MAX_COST_RATIO, COST_FROM, COST_GATE, COST_EPS, GUARANTEE_DELTA)
    in_all = True

    def validate(self, ctx: Context) -> None:
        validate_closed_loop(ctx)

    def run(self, ctx: Context) -> Section:
        return closed_loop_section(ctx, "model", self.name)

    def nothing_checked(self, section: Section, ctx: Context) -> str:
        return cycles_not_gated(section)

    def figures(self, section: Section, ctx: Context) -> list[str]:
        return closed_loop_figures(section, ctx, self.name)

    def describe(self, section: Section, ctx: Context) -> str:
        return closed_loop_description(section)


if __name__ == "__main__":  # python -m harness.checks.closed_loop REPORT_DIR...
    for directory in sys.argv[1:]:
        for figure in redraw_cost_figures(Path(directory)):
            print(figure)
