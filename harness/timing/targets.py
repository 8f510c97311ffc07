"""The performance targets in ``timing.md``: the targets table, and how cost grows with work (the
scaling sweeps).

Read from a benchmark run's ``extra_info`` (:class:`harness.timing.runs.Timing` ``.info``):

- ``kind="scaling"`` (``harness/timing/benchmarks/test_scaling.py``): ``sweep`` (a key of :data:`SWEEPS`),
  ``sizes`` and ``seconds`` (same length), ``load_average``; the slope is refitted here by
  :func:`loglog_fit`, the same fit the benchmark stores;
- ``kind="policy"`` (``test_policy_timing.py``): the batch-1 median per backend against c, the
  policy-latency sweep (not measured again);
- ``kind="time_to_accuracy"`` (variants ``recommended`` and ``baseline``), ``"dataset_throughput"``
  (1 and 2 workers), ``"verify_cache"`` and ``"solver_policy_verify"``: one target row each (the
  time-to-accuracy and dataset build kinds two), with the baseline measured in the same run.

A kind that is absent makes its rows "not measured in this run"; an entry of a known kind that
lacks a key its verdict needs is an error (:func:`validate`), never a silently empty row.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harness.report import pyplot, save_figure
from harness.timing.runs import POLICY_SWEEP, SWEEPS, Timing, loglog_fit

#: the targets' numbers: time to max e_N <= 1% and <= 0.5%, dataset solver share and 2-worker speed-up,
#: the exact-MPC cache speed-up and the column-selective verify time (when an entry does not say)
ACCURACY_TARGETS = ((1.0, "time_to_1pct_s", 90.0), (0.5, "time_to_half_pct_s", 300.0))
SOLVER_SHARE, WORKER_SPEEDUP, CACHE_SPEEDUP, SOLVER_POLICY_S = 0.9, 1.8, 5.0, 120.0
MET, MISSED, ABSENT = "met", "MISSED", "not measured in this run"


@dataclass(frozen=True)
class Sweep:
    """One scaling sweep: seconds against sizes and their log-log fit (None below two sizes)."""

    name: str
    label: str
    unit: str
    one: str
    sizes: list[float]
    seconds: list[float]
    fit: tuple[float, float] | None
    load_average: list[float] | None = None

    @property
    def slope(self) -> float | None:
        return None if self.fit is None else self.fit[0]

    @property
    def linear(self) -> tuple[float, float] | None:
        """``(fixed, per unit)`` of the least-squares line ``seconds = fixed + per_unit * size``: why a
        slope is below 1 (a fixed cost) in the sweep's own units; None with one size."""
        if self.fit is None:
            return None
        per_unit, fixed = np.polyfit(np.asarray(self.sizes, float), np.asarray(self.seconds, float), 1)
        return float(fixed), float(per_unit)


def scaling_sweeps(timings: list[Timing]) -> list[Sweep]:
    """The ``kind="scaling"`` sweeps in :data:`SWEEPS` order (the last entry of a sweep wins)."""
    found = {t.info["sweep"]: t for t in timings if t.kind == "scaling"}
    out = []
    for name, (label, unit, one) in SWEEPS.items():
        if name in found:
            info = found[name].info
            sizes, seconds = [float(v) for v in info["sizes"]], [float(v) for v in info["seconds"]]
            load = info.get("load_average")
            out.append(Sweep(name, label, unit, one, sizes, seconds, loglog_fit(sizes, seconds), load))
    return out


def policy_sweeps(timings: list[Timing]) -> list[Sweep]:
    """Batch-1 policy latency (median) against c, one sweep per backend, fastest at the largest c first."""
    by_backend: dict[str, dict[int, float]] = {}
    for t in timings:
        if t.kind == "policy" and t.n is not None and t.batch == 1:
            by_backend.setdefault(t.backend, {})[t.n] = t.median
    out = []
    for backend, per_c in by_backend.items():
        cs = sorted(per_c)
        seconds = [per_c[c] for c in cs]
        fit = loglog_fit(cs, seconds)
        out.append(
            Sweep(f"{POLICY_SWEEP}:{backend}", f"policy latency ({backend})", "c", "cycle", cs, seconds, fit)
        )
    return sorted(out, key=lambda s: s.seconds[-1])


def _time(seconds: float | None) -> str:
    """A duration in the unit that keeps 3-4 significant digits readable."""
    if seconds is None:
        return "-"
    if abs(seconds) >= 1:
        return f"{seconds:,.2f} s"
    if abs(seconds) >= 1e-3:
        return f"{seconds * 1e3:,.2f} ms"
    return f"{seconds * 1e6:,.2f} us"


def _slope(sweep: Sweep) -> str:
    """The fitted slope to two decimals; a flat sweep's fit (about -4e-16) reads 0.00, not -0.00."""
    return "-" if sweep.slope is None else f"{round(sweep.slope, 2) + 0.0:.2f}"


def _sizes(values: Sequence[float]) -> str:
    return ", ".join(f"{v:g}" for v in values)


def slope_table(timings: list[Timing]) -> list[str]:
    """Markdown rows: each sweep's sizes, seconds, log-log slope and straight-line fit (fixed cost + cost
    per unit) (``timing.md``'s Scaling section and the README's scaling block)."""
    sweeps = scaling_sweeps(timings) + policy_sweeps(timings)
    if not sweeps:
        return []
    lines = [
        "| sweep | sizes | time | log-log slope | linear fit: fixed + per unit | load at start |",
        "|---|---|---|---:|---|---|",
    ]
    for s in sweeps:
        load = "-" if not s.load_average else f"{s.load_average[0]:.2f}"
        line = "-"
        if s.linear is not None:
            fixed, per = s.linear
            line = f"{_time(fixed)} {'-' if per < 0 else '+'} {_time(abs(per))} per {s.one}"
        lines.append(
            f"| {s.label} against {s.unit} | {_sizes(s.sizes)} | {', '.join(_time(v) for v in s.seconds)} | "
            f"{_slope(s)} | {line} | {load} |"
        )
    return lines


def scaling_figures(timings: list[Timing], out_dir: Path) -> list[tuple[str, str]]:
    """``scaling-<sweep>.png`` per sweep and ``scaling-policy_cycles.png`` (every backend): log-log,
    the fit in the legend; a sweep of one size has no line to draw. Returns ``(title, file name)``."""
    made = []
    for s in (s for s in scaling_sweeps(timings) if s.fit is not None):
        title = f"{s.label} against {s.unit}"
        made.append((title, _loglog_figure(out_dir / f"scaling-{s.name}.png", [s], s.unit, s.label, title)))
    policies = [p for p in policy_sweeps(timings) if p.fit is not None]
    if policies:
        title = "policy latency (one control, batch 1, median) against c"
        path = out_dir / f"scaling-{POLICY_SWEEP}.png"
        made.append((title, _loglog_figure(path, policies, "recurrent cycles c", "time per control", title)))
    return made


def _loglog_figure(path: Path, sweeps: list[Sweep], xlabel: str, ylabel: str, title: str) -> str:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4 if len(sweeps) == 1 else 8.4, 4))
    for s in sweeps:
        name = s.label if len(sweeps) == 1 else s.name.partition(":")[2]
        (points,) = ax.plot(s.sizes, s.seconds, "o", label=f"{name} (measured)" if len(sweeps) == 1 else None)
        if s.fit is not None:
            x = np.geomspace(min(s.sizes), max(s.sizes), 50)
            ax.plot(
                x,
                np.exp(s.fit[1]) * x ** s.fit[0],
                "-",
                color=points.get_color(),
                lw=1,
                label=f"{name}: slope {_slope(s)}",
            )
        elif len(sweeps) > 1:
            points.set_label(name)
    ax.set_xscale("log")
    ax.set_yscale("log")
    from matplotlib.ticker import FuncFormatter, NullFormatter

    plain = FuncFormatter(lambda v, _: f"{v:g}")  # 4, not 4 x 10^0
    ax.set_xticks(sorted({v for s in sweeps for v in s.sizes}))
    ax.xaxis.set_major_formatter(plain)
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.yaxis.set_major_formatter(plain)
    values = [v for s in sweeps for v in s.seconds]
    ax.yaxis.set_minor_formatter(plain if max(values) < 10 * min(values) else NullFormatter())
    ax.set(xlabel=xlabel, ylabel=f"{ylabel} [s]", title=title)
    ax.grid(True, which="both", alpha=0.3)
    if len(sweeps) == 1:
        ax.legend(fontsize=8)
    else:
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    return save_figure(fig, path, 120)


def scaling_lines(timings: list[Timing], figures: list[tuple[str, str]]) -> list[str]:
    """The Scaling section: the slope table, what a slope means, the figures."""
    table = slope_table(timings)
    if not table:
        return []
    absent = [name for name in SWEEPS if name not in {s.name for s in scaling_sweeps(timings)}]
    lines = [
        "## Scaling: how cost grows with work",
        "",
        "Log-log least-squares slope of time against size (numpy.polyfit): 1 = linear in the work, "
        "below 1 = a fixed cost still dominates at these sizes (the straight-line fit splits the time "
        "into that fixed cost and a cost per unit). Dataset build and verify: wall time "
        "in process (1 worker); training: seconds per iteration; policy latency: the policy-timing "
        "benchmarks' medians.",
        "",
        *table,
        "",
    ]
    if absent:
        lines += [f"Sweeps {', '.join(absent)}: not measured in this run.", ""]
    lines += [f"![{title}]({name})" for title, name in figures]
    return [*lines, ""] if figures else lines


# -- the targets table -----------------------------------------------------------------------
def _row(
    number: str, target: str, measured: str, baseline: str, goal: str, met: bool, reason: str
) -> dict[str, str]:
    return {
        "number": number,
        "target": target,
        "measured": measured,
        "baseline": baseline,
        "goal": goal,
        "status": MET if met else MISSED,
        "reason": "" if met else reason,
    }


def _absent(number: str, target: str, goal: str, kind: str) -> dict[str, str]:
    return {**_row(number, target, "-", "-", goal, False, f"no kind={kind} benchmark"), "status": ABSENT}


def _infos(timings: list[Timing], kind: str) -> list[dict[str, Any]]:
    return [t.info for t in timings if t.kind == kind]


def _reached(info: dict[str, Any] | None, key: str) -> str:
    """A time to accuracy, or why there is none."""
    if info is None:
        return "not measured"
    if info.get(key) is not None:
        return _time(float(info[key]))
    final = info.get("final_max_eN_percent")
    budget = info.get("budget_s")
    return (
        "not reached"
        + (f" in {_time(float(budget))}" if budget is not None else "")
        + (f" (final max e_N {float(final):.2f}%)" if final is not None else "")
    )


def cache_row(timings: list[Timing]) -> dict[str, str]:
    target = "exact-MPC closed-loop cache: second verify of another policy"
    entries = _infos(timings, "verify_cache")
    if not entries:
        return _absent("1", target, f">= {CACHE_SPEEDUP:g}x faster, identical", "verify_cache")
    i = entries[-1]
    needed = float(i.get("target_speedup", CACHE_SPEEDUP))
    speedup, identical = float(i["speedup"]), bool(i["identical"])
    size = ", ".join(f"{i[k]} {k.replace('_', ' ')}" for k in ("initial_states", "steps") if k in i)
    reasons = [f"speed-up {speedup:.2f}x < {needed:g}x"] if speedup < needed else []
    reasons += [] if identical else ["results not identical to the first verify"]
    return _row(
        "1",
        target + (f" ({size})" if size else ""),
        f"{_time(float(i['second_s']))} ({speedup:.2f}x)",
        f"first verify {_time(float(i['first_s']))}",
        f">= {needed:g}x faster, identical",
        not reasons,
        "; ".join(reasons),
    )


def solver_policy_row(timings: list[Timing]) -> dict[str, str]:
    target = "column-selective solver policy: verify --policy solver:ipopt"
    entries = _infos(timings, "solver_policy_verify")
    if not entries:
        return _absent("2", target, f"<= {SOLVER_POLICY_S:g} s, identical", "solver_policy_verify")
    i = entries[-1]
    limit, seconds, identical = (
        float(i.get("target_s", SOLVER_POLICY_S)),
        float(i["column_selective_s"]),
        bool(i["identical"]),
    )
    if "all_columns_s" in i:
        config = ", ".join(
            f"{i[k]} {k.removeprefix('baseline_').replace('_', ' ')}"
            for k in ("baseline_initial_states", "baseline_steps")
            if k in i
        )
        baseline = f"all columns {_time(float(i['all_columns_s']))}"
        if "baseline_column_selective_s" in i:  # the same smaller run, asking for one column
            baseline += f" vs one column {_time(float(i['baseline_column_selective_s']))}"
        baseline += f" (on {config})" if config else ""
    else:
        baseline = "not measured"
    reasons = [f"{_time(seconds)} > {_time(limit)}"] if seconds > limit else []
    reasons += [] if identical else ["results not identical to solving every column"]
    where = f" ({i['initial_states']} initial states)" if "initial_states" in i else ""
    return _row(
        "2",
        target + where,
        _time(seconds),
        baseline,
        f"<= {limit:g} s, identical",
        not reasons,
        "; ".join(reasons),
    )


def accuracy_rows(timings: list[Timing]) -> list[dict[str, str]]:
    variants = {str(i["variant"]): i for i in _infos(timings, "time_to_accuracy")}
    rec, base = variants.get("recommended"), variants.get("baseline")
    rows = []
    for number, (percent, key, limit) in zip(("3a", "3b"), ACCURACY_TARGETS, strict=True):
        target = f"time to max e_N <= {percent:g}% (N = 1..15, held-out vehicle points)"
        goal = f"<= {limit:g} s"
        if rec is None:
            rows.append(_absent(number, target, goal, "time_to_accuracy (variant recommended)"))
            continue
        got = rec.get(key)
        met = got is not None and float(got) <= limit
        reason = f"{_time(float(got))} > {_time(limit)}" if got is not None else _reached(rec, key)
        rows.append(_row(number, target, _reached(rec, key), _reached(base, key), goal, met, reason))
    return rows


def dataset_rows(timings: list[Timing]) -> list[dict[str, str]]:
    by_workers = {int(i["workers"]): i for i in _infos(timings, "dataset_throughput")}
    share_target, speed_target = (
        "dataset build: share of wall time in solver calls",
        "dataset build: 1 -> 2 workers",
    )
    share_goal, speed_goal = f">= {SOLVER_SHARE:g}", f">= {WORKER_SPEEDUP:g}x"
    if not by_workers:
        kind = "dataset_throughput"
        return [_absent("4a", share_target, share_goal, kind), _absent("4b", speed_target, speed_goal, kind)]
    shares = {w: float(i["solver_share"]) for w, i in sorted(by_workers.items())}
    worst = min(shares, key=shares.get)
    calls = by_workers.get(1, {}).get("solve_call_share")
    rows = [
        _row(
            "4a",
            share_target,
            ", ".join(f"{shares[w]:.3f} ({w} worker{'s' * (w > 1)})" for w in shares),
            "-" if calls is None else f"Solver.solve calls {float(calls):.3f} (1 worker)",
            share_goal,
            shares[worst] >= SOLVER_SHARE,
            f"{shares[worst]:.3f} < {SOLVER_SHARE:g} with {worst} worker(s)",
        )
    ]
    two, one = by_workers.get(2), by_workers.get(1)
    if two is None or "speedup_vs_1_worker" not in two:
        rows.append(
            _absent("4b", speed_target, speed_goal, "dataset_throughput (workers 2, speedup_vs_1_worker)")
        )
        return rows
    speedup = float(two["speedup_vs_1_worker"])
    per_core = two.get("solves_per_s_per_core")
    measured = f"{speedup:.2f}x" + ("" if per_core is None else f"; {float(per_core):,.1f} solves/s per core")
    baseline = (
        "-" if one is None or "rows_per_s" not in one else f"1 worker {float(one['rows_per_s']):,.1f} rows/s"
    )
    rows.append(
        _row(
            "4b",
            speed_target,
            measured,
            baseline,
            speed_goal,
            speedup >= WORKER_SPEEDUP,
            f"{speedup:.2f}x < {WORKER_SPEEDUP:g}x",
        )
    )
    return rows


def scaling_row(timings: list[Timing]) -> dict[str, str]:
    target, goal = "how cost grows with work: a figure and a slope per sweep", "every sweep measured"
    sweeps = {s.name: s for s in scaling_sweeps(timings)}
    policies = policy_sweeps(timings)
    if not sweeps and not policies:
        return _absent("5", target, goal, "scaling")
    slopes = [f"{name} {_slope(s)}" for name, s in sweeps.items()]
    slopes += [f"policy {p.name.partition(':')[2]} {_slope(p)}" for p in policies[:1]]
    absent = [name for name in SWEEPS if name not in sweeps] + ([] if policies else [POLICY_SWEEP])
    single = [name for name, s in sweeps.items() if s.slope is None]
    single += [] if not policies or any(p.slope is not None for p in policies) else [POLICY_SWEEP]
    reasons = ([f"not measured: {', '.join(absent)}"] if absent else []) + (
        [f"one size only (no slope): {', '.join(single)}"] if single else []
    )
    return _row("5", target, "slopes: " + ", ".join(slopes), "-", goal, not reasons, "; ".join(reasons))


ORDER = {MISSED: 0, ABSENT: 1, MET: 2}


def target_rows(timings: list[Timing]) -> list[dict[str, str]]:
    """One row per performance target: missed first, then not measured, then met (numbered order within)."""
    rows = [
        cache_row(timings),
        solver_policy_row(timings),
        *accuracy_rows(timings),
        *dataset_rows(timings),
        scaling_row(timings),
    ]
    return sorted(rows, key=lambda r: ORDER[r["status"]])


def targets_lines(timings: list[Timing], busy: bool, figure: str | None = None) -> list[str]:
    """The "Performance targets" section: the table, then the time-to-accuracy levers and variants."""
    lines = ["## Performance targets", ""]
    if busy:
        lines += [
            "**Measured on a busy machine (see the warning above): a missed time target may be the load.**",
            "",
        ]
    lines += [
        "| # | what | measured | baseline (same run) | target | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for r in target_rows(timings):
        verdict = {MET: "met", MISSED: f"**MISSED**: {r['reason']}", ABSENT: f"{ABSENT} ({r['reason']})"}
        lines.append(
            f"| {r['number']} | {r['target']} | {r['measured']} | {r['baseline']} | {r['goal']} | "
            f"{verdict[r['status']]} |"
        )
    lines.append("")
    variants = _infos(timings, "time_to_accuracy")
    for i in variants:
        parts = [f"`{i['command']}`" if i.get("command") else ""]
        parts += [
            f"{k.replace('_', ' ')} {i[k]:g}" if isinstance(i.get(k), int | float) else ""
            for k in ("it_per_s", "threads", "batch", "final_max_eN_percent")
        ]
        lines.append(f"- time to accuracy, {i['variant']}: " + "; ".join(p for p in parts if p))
    levers = {k: v for i in variants for k, v in (i.get("levers") or {}).items()}
    if levers:
        lines += ["", "Levers measured for time to accuracy:", ""]
        lines += [f"- **{name}**: {finding}" for name, finding in levers.items()]
    if figure:
        lines += ["", f"![max e_N against training time]({figure})"]
    return lines + [""] if variants else lines


def accuracy_figure(timings: list[Timing], path: Path) -> str | None:
    """Max e_N [%] against wall time per time-to-accuracy variant, the targets marked; None without one."""
    curves = [(str(i["variant"]), i.get("curve") or []) for i in _infos(timings, "time_to_accuracy")]
    curves = [(name, np.asarray(c, dtype=float)) for name, c in curves if len(c)]
    if not curves:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4))
    for name, c in curves:
        ax.plot(c[:, 0], c[:, 1], marker="o", ms=3, label=name)
    for percent, _, limit in ACCURACY_TARGETS:
        ax.axhline(percent, color="k", ls="--", lw=0.8)
        ax.axvline(limit, color="k", ls=":", lw=0.8)
    ax.set_yscale("log")
    ax.set(
        xlabel="training wall time [s]",
        ylabel="max e_N over N = 1..15 [%]",
        title="Time to accuracy (targets dashed)",
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, 120)
