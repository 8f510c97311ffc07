"""pytest-benchmark JSON -> ``timing.md`` (a table per horizon) and the time-vs-N figure.

Every table compares everything at the same N (policies at c = N cycles) with the median,
99th percentile, worst case and interquartile range of the per-call time, the share of the
timed problems certified optimal, and two speed-ups: against ipopt (its faster start, cold or
warm) and against the fastest exact solver at that N (any solver, any start). Both references
are the best the exact side's core calls (kind ``solver``) achieved in the same run, so the
ratios are conservative; RTI steps (kind ``rti``), the Python calls around a core call
(``wrapper``) and the whole certified solve (``wall``) are shown beside them but never count
as a reference. Also: the overhead split (core / Python / certificate / wall) at
:data:`TARGET_N`, the closed loop at N = c = 15 (time per step and ``L / L_ipopt``), the RTI
claim (:func:`rti_claim`), and a loud warning when the machine was busy at the start. The performance
targets table and the scaling sweeps (section and figures) come from :mod:`harness.timing.targets`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from harness.checks.closed_loop import MAX_COST_RATIO
from harness.io import write_text_atomic
from harness.report import pyplot, save_figure
from harness.timing import targets
from harness.timing.runs import REQUIRED, Timing, load_run

#: required speed-up of one control at c = 15 through the native backend, per exact solver at N = 15
TARGETS = {"ipopt": 40.0, "fatrop": 10.0}
TARGET_N = 15
TARGET_BACKEND = "native"
#: kinds of the per-N tables: core solver calls, RTI steps, the Python calls around them, policies
PER_N_KINDS = ("solver", "rti", "wrapper", "wall", "policy")
#: the closed-loop benchmark's controllers compared by the RTI claim
RTI_CONTROLLER, RMPC_CONTROLLER = "acados-rti", "rmpc native"
#: the problem the closed loop and the per-N tables time (``harness/timing/benchmarks/conftest.py``): a
#: per-problem latency row of this problem times the same RTI step
BENCH_PROBLEM = "vehicle"


def per_horizon(timings: list[Timing]) -> dict[int, list[Timing]]:
    """Batch-1 timings (solver core calls, RTI steps, Python calls, wall, policies) by N, fastest first."""
    out: dict[int, list[Timing]] = {}
    for t in timings:
        if t.kind in PER_N_KINDS and t.n is not None:
            out.setdefault(t.n, []).append(t)
    return {n: sorted(rows, key=lambda t: t.median) for n, rows in sorted(out.items())}


def reference_times(rows: list[Timing]) -> dict[str, float | None]:
    """At one N: ipopt's best median, fatrop's best, and the fastest exact solver's (core calls of
    converged solvers only: never an RTI step, a Python call or a wall time)."""
    solvers = [t for t in rows if t.kind == "solver"]

    def best(name: str | None) -> float | None:
        times = [t.median for t in solvers if name is None or t.backend == name]
        return min(times) if times else None

    return {"ipopt": best("ipopt"), "fatrop": best("fatrop"), "fastest exact": best(None)}


def target_verdict(timings: list[Timing]) -> dict[str, Any] | None:
    """Native at c = 15 against ipopt and fatrop at N = 15 in the same run, and whether TARGETS are met."""
    rows = per_horizon(timings).get(TARGET_N, [])
    fast = [t for t in rows if t.kind == "policy" and t.backend == TARGET_BACKEND]
    refs = reference_times(rows)
    if not fast:
        return None
    out: dict[str, Any] = {"native_median_s": fast[0].median}
    for solver, needed in TARGETS.items():
        if refs[solver] is not None:
            ratio = refs[solver] / fast[0].median
            out[solver] = {"median_s": refs[solver], "ratio": ratio, "target": needed, "met": ratio >= needed}
    return out


def fastest_exact(rows: list[Timing]) -> Timing | None:
    """The fastest core call of a converged solver among ``rows`` (one N), any start."""
    solvers = [t for t in rows if t.kind == "solver"]
    return min(solvers, key=lambda t: t.median) if solvers else None


def overhead_split(timings: list[Timing], n: int = TARGET_N) -> list[dict[str, Any]]:
    """Per backend and start at N = ``n``: the core call, the Python-call overhead (wrapper - core),
    the certificate (wall - wrapper) and the wall time, all medians in seconds."""
    by_key: dict[tuple[str, str], dict[str, Timing]] = {}
    for t in timings:
        if t.n == n and t.kind in ("solver", "rti", "wrapper", "wall"):
            layer = "core" if t.kind in ("solver", "rti") else t.kind
            by_key.setdefault((t.backend, t.start), {})[layer] = t
    rows = []
    for (backend, start), layers in by_key.items():
        core, wrapper, wall = (layers.get(k) for k in ("core", "wrapper", "wall"))
        if core is None or (wrapper is None and wall is None):
            continue
        rows.append(
            {
                "backend": backend,
                "start": start,
                "exact": core.kind == "solver",
                "core_s": core.median,
                "wrapper_s": None if wrapper is None else wrapper.median,
                "overhead_s": None if wrapper is None else wrapper.median - core.median,
                "certificate_s": None if wrapper is None or wall is None else wall.median - wrapper.median,
                "wall_s": None if wall is None else wall.median,
                "wall_p99_s": None if wall is None else wall.p99,
                "certified": _certified(wall or wrapper),
            }
        )
    return sorted(rows, key=lambda r: r["wall_s"] if r["wall_s"] is not None else r["core_s"])


def closed_loop(timings: list[Timing]) -> list[dict[str, Any]]:
    """The closed-loop benchmark's controllers: time per step (median, p99, worst), L and L / L_ipopt."""
    rows = [t for t in timings if t.kind == "closed_loop"]
    ipopt = next((t.info["L_mean"] for t in rows if t.backend == "ipopt"), None)
    out = []
    for t in sorted(rows, key=lambda t: t.info["step_median_s"]):
        i = t.info
        out.append(
            {
                "controller": t.backend,
                "N": t.n,
                "median_s": float(i["step_median_s"]),
                "p99_s": float(i["step_p99_s"]),
                "worst_s": float(i["step_max_s"]),
                "steps": int(i.get("steps", 0)),
                "states": int(i.get("states", 0)),
                "L": float(i["L_mean"]),
                "L_ratio": float(i["L_mean"]) / ipopt if ipopt else None,
                "failed_steps": int(i.get("failed_steps", 0)),
                "reference": i.get("reference", "?"),
            }
        )
    return out


def rti_steps(timings: list[Timing], n: int, closed_loop_row: dict[str, Any]) -> list[dict[str, Any]]:
    """Every timing of one SQP-RTI step at N = ``n`` in the run, fastest first: ``source``,
    ``median_s``, ``p99_s`` (None when the benchmark kept none). The closed loop's step (``Solver.solve``
    warm-started), the per-N step (the generated solver's call alone) and its ``Solver.solve`` call,
    and the per-problem latency benchmark's step on :data:`BENCH_PROBLEM`."""
    steps = [
        {
            "source": "the closed-loop step (Solver.solve)",
            "median_s": closed_loop_row["median_s"],
            "p99_s": closed_loop_row["p99_s"],
        }
    ]
    for t in timings:
        if t.n != n or t.backend != RTI_CONTROLLER:
            continue
        if t.kind == "rti":
            source = "the per-N step, the solver's call alone"
        elif t.kind == "wrapper":
            source = "the per-N step through Solver.solve"
        elif (
            t.kind == "problem_latency"
            and t.info.get("role") == "rti"
            and t.info.get("problem") == BENCH_PROBLEM
        ):
            source = f"the per-problem latency benchmark's step on {BENCH_PROBLEM}"
        else:
            continue
        steps.append({"source": f"{source}, `{t.name}`", "median_s": t.median, "p99_s": t.p99})
    return sorted(steps, key=lambda step: step["median_s"])


def rti_claim(timings: list[Timing]) -> dict[str, Any] | None:
    """RMPC (native) against acados SQP-RTI in the same run, at N = c = 15.

    RTI's time per step is the fastest of :func:`rti_steps` (``rti_source`` names it, ``rti_steps``
    holds them all): a speed claim is measured against the baseline at its best. RMPC's is its
    closed-loop step, the loop whose L is compared. ``speed_ratio`` = RTI's median / RMPC's;
    ``L_excess`` = L_RMPC / L_RTI - 1. Held when RMPC is faster (ratio > 1) and
    ``L_excess <= MAX_COST_RATIO.default`` (one-sided, as the closed-loop claim: a lower L than RTI's
    is not a failure).
    """
    rows = {r["controller"]: r for r in closed_loop(timings)}
    loop, rmpc = rows.get(RTI_CONTROLLER), rows.get(RMPC_CONTROLLER)
    if loop is None or rmpc is None:
        return None
    steps = rti_steps(timings, rmpc["N"], loop)
    fastest = steps[0]
    threshold = MAX_COST_RATIO.default
    ratio = fastest["median_s"] / rmpc["median_s"]
    excess = rmpc["L"] / loop["L"] - 1 if loop["L"] > 0 else float("nan")
    faster, as_good = ratio > 1, bool(excess <= threshold)
    return {
        "N": rmpc["N"],
        "rti_step_s": fastest["median_s"],
        "rti_source": fastest["source"],
        "rti_steps": steps,
        "rmpc_step_s": rmpc["median_s"],
        "rti_p99_s": fastest["p99_s"],
        "rmpc_p99_s": rmpc["p99_s"],
        "speed_ratio": ratio,
        "L_rti": loop["L"],
        "L_rmpc": rmpc["L"],
        "L_excess": excess,
        "threshold": threshold,
        "faster": faster,
        "within": as_good,
        "held": faster and as_good,
    }


def rti_claim_text(claim: dict[str, Any]) -> str:
    """The RTI claim's numbers in one line (the reproduce claims table and timing.md): which RTI timing
    it used, the others beside it, and RMPC's closed-loop step."""
    others = "; ".join(
        f"{step['source']}: {_us(step['median_s'])} us"
        for step in claim["rti_steps"]
        if step["source"] != claim["rti_source"]
    )
    return (
        f"RTI {_us(claim['rti_step_s'])} us/step, the fastest of the run's RTI timings at N = {claim['N']} "
        f"(used: {claim['rti_source']}{'; also ' + others if others else ''}) vs RMPC "
        f"{_us(claim['rmpc_step_s'])} us/step in the closed loop (median; p99 "
        f"{_us(claim['rti_p99_s']) or 'n/a'} vs {_us(claim['rmpc_p99_s'])}): speed ratio RTI / RMPC "
        f"{claim['speed_ratio']:,.2f}x; "
        f"L_RMPC/L_RTI - 1 = {claim['L_excess']:+.2%} (threshold {claim['threshold']:.0%})"
    )


def load_warning(meta: dict[str, Any]) -> str | None:
    """A bold line when the 1-minute load at the start of the run exceeded half the cores."""
    cores = meta.get("cpu_count")
    loads = [meta.get(k) for k in ("load_average_before", "load_average")]
    first = [float(v[0]) for v in loads if v]
    if not cores or not first or max(first) <= cores / 2:
        return None
    return (
        f"**Warning: the load average at the start of the run ({max(first):.2f}) exceeded half the "
        f"cores ({cores} cores): other work competed for the CPU, so these timings (above all the p99 "
        "and worst cases) are not reliable. Rerun on a quiet machine (`uptime`).**"
    )


def _us(seconds: float | None) -> str:
    return "" if seconds is None else f"{seconds * 1e6:,.1f}"


def _ratio(ref: float | None, t: Timing) -> str:
    return "" if ref is None else f"{ref / t.median:,.1f}x"


def _tail(t: Timing, value: float | None) -> str:
    """A p99 or worst case; starred when a round averaged several calls."""
    return "" if value is None else _us(value) + ("*" if t.iterations > 1 else "")


def _certified(t: Timing) -> str:
    """Success by the certificate (rti: the QP's success and the distance from the optimum)."""
    info = t.info
    if t.kind == "rti":
        parts = []
        if "qp_success_rate" in info:
            parts.append(f"QP {info['qp_success_rate']:.0%}")
        if "max_du_from_optimum" in info:
            parts.append(f"max abs(u - u*) {info['max_du_from_optimum']:.1e}")
        return ", ".join(parts)
    if "certified_rate" in info:
        qp = f"QP {info['qp_success_rate']:.0%}, certified " if "qp_success_rate" in info else ""
        return f"{qp}{info['certified_rate']:.0%}"
    return ""


def _load(values: Any) -> str:
    return ", ".join(f"{v:.2f}" for v in values) if values else "?"


#: kinds with a section of their own (the performance targets, the scaling sweeps), not "Other benchmarks"
SECTION_KINDS = tuple(REQUIRED)


def markdown(
    meta: dict[str, Any],
    timings: list[Timing],
    json_name: str,
    figure: str | None,
    extra_figures: dict[str, Any] | None = None,
) -> str:
    """The whole ``timing.md``; ``extra_figures``: ``{"scaling": [(title, file)], "accuracy": file}``."""
    extra_figures = extra_figures or {}
    lines = ["# Timing: exact solvers and RMPC policy backends", ""]
    warning = load_warning(meta)
    if warning:
        lines += [warning, ""]
    versions = ", ".join(f"{k} {v}" for k, v in (meta.get("versions") or {}).items())
    load = f"load average at start: {_load(meta.get('load_average'))}"
    if meta.get("load_average_before"):
        load += f" (before pytest started: {_load(meta['load_average_before'])})"
    if meta.get("load_average_end"):
        load += f"; at the end: {_load(meta['load_average_end'])}"
    lines += [
        f"- Run: {meta.get('datetime', '?')} from `{json_name}`",
        f"- CPU: {meta.get('cpu_model') or meta.get('cpu', {}).get('brand_raw', '?')}, "
        f"{meta.get('cpu_count', '?')} cores; {load}",
        f"- Python {meta.get('python_version', '?')}; {versions}",
        f"- Policy timed: {', '.join(meta.get('policies') or ['-'])}",
        "- Times are per call (one control for one state, or one N-step solve): median, 99th "
        "percentile, worst case and interquartile range over the benchmark's rounds (* : a round "
        "averaged several calls, so p99 and worst are of averages); speed-ups are ipopt's faster "
        "start / this, and the fastest exact solver at that N (any solver, any start) / this.",
        "- Kinds: `solver` the converged solver's own call (the core time); `rti` one acados "
        "SQP-RTI iteration (no exact solve); `wrapper` the backend's whole Python `Solver.solve` "
        "(minus the core: the Python-call overhead); `wall` the whole `get_solver(...).solve`, "
        "certificate included; `policy` an RMPC backend at c = N. Only `solver` rows are ever a "
        'reference ("ipopt", "fastest exact").',
        "- certified: the share of the timed problems whose `get_solver(...).solve` solution is "
        "certified optimal (harness.solvers.certificate); for `rti` the share whose QP succeeded and the "
        "largest distance of its controls from ipopt's optimum.",
        "",
    ]
    lines += targets.targets_lines(timings, warning is not None, extra_figures.get("accuracy"))
    verdict = target_verdict(timings)
    if verdict:
        lines += [f"## Target: one control at c = {TARGET_N} through the native path", ""]
        lines.append(f"native median {_us(verdict['native_median_s'])} us.")
        for solver in TARGETS:
            if solver in verdict:
                v = verdict[solver]
                lines.append(
                    f"- {solver} at N = {TARGET_N}: {_us(v['median_s'])} us -> {v['ratio']:,.1f}x faster "
                    f"(target >= {v['target']:g}x): **{'met' if v['met'] else 'NOT met'}**"
                )
        best = fastest_exact(per_horizon(timings).get(TARGET_N, []))
        if best is not None:
            lines.append(
                f"- the fastest exact solver at N = {TARGET_N}, {best.label}: {_us(best.median)} us -> "
                f"{best.median / verdict['native_median_s']:,.1f}x"
            )
        lines.append("")
    lines += _closed_loop_lines(timings)
    lines += _overhead_lines(timings)
    if figure:
        lines += [f"![computation time against N]({figure})", ""]
    for n, rows in per_horizon(timings).items():
        refs = reference_times(rows)
        lines += [f"## N = {n}", ""]
        lines.append(
            "| backend | kind | median [us] | p99 [us] | worst [us] | IQR [us] | rounds | certified "
            "| vs ipopt | vs fastest exact |"
        )
        lines.append("|---|---|---:|---:|---:|---:|---:|---|---:|---:|")
        for t in rows:
            lines.append(
                f"| {t.label} | {t.kind} | {_us(t.median)} | {_tail(t, t.p99)} | {_tail(t, t.worst)} | "
                f"{_us(t.iqr)} | {t.rounds} | {_certified(t)} | "
                f"{_ratio(refs['ipopt'], t)} | {_ratio(refs['fastest exact'], t)} |"
            )
        lines.append("")
    throughput = sorted((t for t in timings if t.kind == "throughput"), key=lambda t: t.median)
    if throughput:
        lines += ["## Batched throughput (every cycle)", ""]
        lines.append("| backend | batch | cycles | median per call [ms] | IQR [ms] | controls/s |")
        lines.append("|---|---:|---:|---:|---:|---:|")
        for t in throughput:
            lines.append(
                f"| {t.label} | {t.batch} | {t.n} | {t.median * 1e3:,.3f} | {t.iqr * 1e3:,.3f} | "
                f"{t.batch / t.median:,.0f} |"
            )
        lines.append("")
        lines.append("A control here is all of pi^1..pi^C for one state.")
        lines.append("")
    lines += targets.scaling_lines(timings, extra_figures.get("scaling", []))
    others = [t for t in timings if t.kind not in (*PER_N_KINDS, *SECTION_KINDS, "throughput", "closed_loop")]
    if others:
        lines += [
            "## Other benchmarks",
            "",
            "| benchmark | median [ms] | IQR [ms] | rounds |",
            "|---|---:|---:|---:|",
        ]
        lines += [f"| {t.name} | {t.median * 1e3:,.3f} | {t.iqr * 1e3:,.3f} | {t.rounds} |" for t in others]
        lines.append("")
    return "\n".join(lines)


def _closed_loop_lines(timings: list[Timing]) -> list[str]:
    rows = closed_loop(timings)
    if not rows:
        return []
    n, first = rows[0]["N"], rows[0]
    lines = [
        f"## Closed loop at N = c = {n}",
        "",
        f"{first['states']} initial states x {first['steps']} steps, reference `{first['reference']}`, "
        "nominal model. Time per control step: the controller's call alone (MPC: the backend's "
        "`Solver.solve` warm-started with its shifted solution, without the certificate). L: the mean "
        "closed-loop cost over the initial states; failed steps: MPC steps not certified optimal "
        "(RTI: failed QPs).",
        "",
        "| controller | median [us] | p99 [us] | worst [us] | vs ipopt (median) | L | L / L_ipopt "
        "| failed steps |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    ipopt = next((r["median_s"] for r in rows if r["controller"] == "ipopt"), None)
    for r in rows:
        speed = "" if ipopt is None else f"{ipopt / r['median_s']:,.1f}x"
        ratio = "" if r["L_ratio"] is None else f"{r['L_ratio']:.4f}"
        lines.append(
            f"| {r['controller']} | {_us(r['median_s'])} | {_us(r['p99_s'])} | {_us(r['worst_s'])} | "
            f"{speed} | {r['L']:.4g} | {ratio} | {r['failed_steps']} |"
        )
    lines.append("")
    claim = rti_claim(timings)
    if claim:
        lines += [
            f"RMPC (native) against acados SQP-RTI: {rti_claim_text(claim)}: "
            f"**{'held' if claim['held'] else 'not held'}** (held: RMPC faster and its L within the "
            "threshold of RTI's).",
            "",
        ]
    return lines


def _overhead_lines(timings: list[Timing]) -> list[str]:
    rows = overhead_split(timings)
    if not rows:
        return []
    lines = [
        f"## Overhead split at N = {TARGET_N}",
        "",
        "Medians: core = the solver's own call; Python overhead = `Solver.solve` - core; certificate "
        "= `get_solver(...).solve` - `Solver.solve`; wall = the whole `get_solver(...).solve`. Each is "
        "a difference of medians of separate benchmarks: within the rows' IQR it is noise (even "
        "negative).",
        "",
        "| backend | start | core [us] | Python overhead [us] | certificate [us] | wall [us] | wall p99 [us] "
        "| core share of wall | certified |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        share = "" if r["wall_s"] is None else f"{r['core_s'] / r['wall_s']:.0%}"
        name = r["backend"] + ("" if r["exact"] else " (RTI)")
        lines.append(
            f"| {name} | {r['start']} | {_us(r['core_s'])} | {_us(r['overhead_s'])} | "
            f"{_us(r['certificate_s'])} | {_us(r['wall_s'])} | {_us(r['wall_p99_s'])} | {share} | "
            f"{r['certified']} |"
        )
    lines.append("")
    return lines


def figure(timings: list[Timing], path: Path) -> Path:
    """Median time against N (IQR as error bars), log scale: every solver start and policy backend."""
    plt = pyplot()

    series: dict[str, list[Timing]] = {}
    for rows in per_horizon(timings).values():
        for t in rows:
            if t.kind in ("solver", "rti", "policy"):  # the Python-call and wall rows: in the tables
                series.setdefault(t.label, []).append(t)
    fig, ax = plt.subplots(figsize=(9, 5.5))
    # one colour per solver (cold solid, warm dashed) and per policy backend (dotted)
    names = sorted({(rows[0].kind == "policy", rows[0].backend) for rows in series.values()})
    colours = {name: plt.get_cmap("tab20")(i % 20) for i, (_, name) in enumerate(names)}
    for label, rows in sorted(series.items(), key=lambda kv: (kv[1][0].kind == "policy", kv[0])):
        rows.sort(key=lambda t: t.n)
        first = rows[0]
        med = [t.median * 1e3 for t in rows]
        err = [[(t.median - t.q1) * 1e3 for t in rows], [(t.q3 - t.median) * 1e3 for t in rows]]
        if first.kind == "rti":
            line, marker = "-.", "D"
        elif first.kind == "solver":
            line, marker = ("-", "o") if first.start != "warm" else ("--", "s")
        else:
            line, marker = ":", "^"
        ax.errorbar(
            [t.n for t in rows], med, yerr=err, ls=line, marker=marker, color=colours[first.backend],
            capsize=2, label=label, alpha=0.9,
        )  # fmt: skip
    ax.set_yscale("log")
    ax.set_xlabel("prediction horizon N (solvers) / recurrent cycles c (RMPC)")
    ax.set_ylabel("computation time per control [ms]")
    ax.set_title("Exact MPC solvers vs RMPC policy backends (median, IQR)")
    ax.grid(True, which="both", alpha=0.3)
    if series:  # a run of other benchmarks only (e.g. the scaling sweeps) has no time-against-N line
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    save_figure(fig, path, 130)
    return path


def write_report(json_path: Path, out_dir: Path) -> tuple[Path, Path, dict[str, Any] | None]:
    """Write ``out_dir/timing.md``, ``out_dir/timing.png`` and the scaling and time-to-accuracy
    figures beside them; returns the first two and the target verdict."""
    meta, timings = load_run(json_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    png = figure(timings, out_dir / "timing.png")
    extra = {
        "scaling": targets.scaling_figures(timings, out_dir),
        "accuracy": targets.accuracy_figure(timings, out_dir / "time-to-accuracy.png"),
    }
    try:
        json_name = str(Path(json_path).resolve().relative_to(out_dir.resolve()))
    except ValueError:
        json_name = str(json_path)
    md = out_dir / "timing.md"
    write_text_atomic(md, markdown(meta, timings, json_name, png.name, extra))
    return md, png, target_verdict(timings)
