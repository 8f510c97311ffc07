"""pytest-benchmark JSON -> ``timing.md`` (a table per horizon) and the time-vs-N figure.

Every table compares everything at the same N (policies at c = N cycles) with the
median and interquartile range of the per-call time, and two speed-ups: against ipopt
(its faster start, cold or warm) and against the fastest exact solver at that N (any
solver, any start). Both references are the best the exact side achieved in the same
run, so the ratios are conservative.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harness.errors import HarnessError
from harness.io import read_json, write_text_atomic
from harness.report import pyplot, save_figure

#: required speed-up of one control at c = 15 through the native backend, per exact solver at N = 15
TARGETS = {"ipopt": 40.0, "fatrop": 10.0}
TARGET_N = 15
TARGET_BACKEND = "native"


class BenchReportError(HarnessError):
    """A benchmark JSON that is missing, unreadable, or holds no timings."""


@dataclass(frozen=True)
class Timing:
    """One benchmark: what was timed and the distribution of its per-call time (seconds)."""

    kind: str  # solver | policy | throughput | anything else a benchmark declares
    backend: str
    start: str
    n: int | None
    batch: int
    median: float
    q1: float
    q3: float
    rounds: int
    name: str

    @property
    def label(self) -> str:
        if self.kind == "solver":
            return f"{self.backend} ({self.start})"
        if self.kind in ("policy", "throughput"):
            return f"rmpc {self.backend}"
        return self.name

    @property
    def iqr(self) -> float:
        return self.q3 - self.q1


def load_run(path: Path) -> tuple[dict[str, Any], list[Timing]]:
    """``(machine_info + datetime, timings)`` from a ``--benchmark-json`` file."""
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("benchmarks"), list):
        raise BenchReportError(f"{path} is not a pytest-benchmark JSON file (no 'benchmarks' list)")
    try:
        timings = _timings(data["benchmarks"])
    except (TypeError, ValueError, KeyError, AttributeError) as err:
        raise BenchReportError(
            f"{path}: a benchmark entry is malformed ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(data.get("machine_info", {}), dict):
        raise BenchReportError(f"{path}: machine_info is not an object")
    if not timings:
        raise BenchReportError(f"{path} holds no timings (was it run with --benchmark-disable?)")
    meta = dict(data.get("machine_info") or {})
    meta["datetime"] = data.get("datetime", "")
    meta["policies"] = sorted(
        {str(b["extra_info"]["policy"]) for b in data["benchmarks"] if "policy" in b["extra_info"]}
    )
    return meta, timings


def _timings(benchmarks: list[Any]) -> list[Timing]:
    """One Timing per benchmark with statistics (entries normalised: ``extra_info`` a dict)."""
    timings = []
    for bench in benchmarks:
        bench["extra_info"] = bench.get("extra_info") or {}
        if not isinstance(bench["extra_info"], dict):
            raise TypeError("extra_info is not an object")
        stats, info = bench.get("stats") or {}, bench["extra_info"]
        if "median" not in stats:
            continue
        timings.append(
            Timing(
                kind=str(info.get("kind", bench.get("group") or "other")),
                backend=str(info.get("backend", bench.get("name", "?"))),
                start=str(info.get("start", "")),
                n=int(info["N"]) if "N" in info else None,
                batch=int(info.get("batch", 1)),
                median=float(stats["median"]),
                q1=float(stats["q1"]),
                q3=float(stats["q3"]),
                rounds=int(stats.get("rounds", 0)),
                name=str(bench.get("name", "?")),
            )
        )
    return timings


def per_horizon(timings: list[Timing]) -> dict[int, list[Timing]]:
    """Batch-1 timings (solvers and policies) grouped by N, fastest first."""
    out: dict[int, list[Timing]] = {}
    for t in timings:
        if t.kind in ("solver", "policy") and t.n is not None:
            out.setdefault(t.n, []).append(t)
    return {n: sorted(rows, key=lambda t: t.median) for n, rows in sorted(out.items())}


def reference_times(rows: list[Timing]) -> dict[str, float | None]:
    """At one N: ipopt's best median, fatrop's best, and the fastest exact solver's."""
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


def _us(seconds: float) -> str:
    return f"{seconds * 1e6:,.1f}"


def _ratio(ref: float | None, t: Timing) -> str:
    return "" if ref is None else f"{ref / t.median:,.1f}x"


def markdown(meta: dict[str, Any], timings: list[Timing], json_name: str, figure: str | None) -> str:
    """The whole ``timing.md``."""
    lines = ["# Timing: exact solvers and RMPC policy backends", ""]
    versions = ", ".join(f"{k} {v}" for k, v in (meta.get("versions") or {}).items())
    load = meta.get("load_average")
    lines += [
        f"- Run: {meta.get('datetime', '?')} from `{json_name}`",
        f"- CPU: {meta.get('cpu_model') or meta.get('cpu', {}).get('brand_raw', '?')}, "
        f"{meta.get('cpu_count', '?')} cores; load average at start: "
        + (", ".join(f"{v:.2f}" for v in load) if load else "?"),
        f"- Python {meta.get('python_version', '?')}; {versions}",
        f"- Policy timed: {', '.join(meta.get('policies') or ['-'])}",
        "- Times are per call (one control for one state, or one N-step solve), median and "
        "interquartile range over the benchmark's rounds; speed-ups are ipopt's faster start / "
        "this, and the fastest exact solver at that N (any solver, any start) / this.",
        "",
    ]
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
        lines.append("")
    if figure:
        lines += [f"![computation time against N]({figure})", ""]
    for n, rows in per_horizon(timings).items():
        refs = reference_times(rows)
        lines += [f"## N = {n}", ""]
        lines.append("| backend | kind | median [us] | IQR [us] | rounds | vs ipopt | vs fastest exact |")
        lines.append("|---|---|---:|---:|---:|---:|---:|")
        for t in rows:
            lines.append(
                f"| {t.label} | {t.kind} | {_us(t.median)} | {_us(t.iqr)} | {t.rounds} | "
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
    others = [t for t in timings if t.kind not in ("solver", "policy", "throughput")]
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


def figure(timings: list[Timing], path: Path) -> Path:
    """Median time against N (IQR as error bars), log scale: every solver start and policy backend."""
    plt = pyplot()

    series: dict[str, list[Timing]] = {}
    for rows in per_horizon(timings).values():
        for t in rows:
            series.setdefault(t.label, []).append(t)
    fig, ax = plt.subplots(figsize=(9, 5.5))
    # one colour per solver (cold solid, warm dashed) and per policy backend (dotted)
    names = sorted({(rows[0].kind != "solver", rows[0].backend) for rows in series.values()})
    colours = {name: plt.get_cmap("tab10")(i % 10) for i, (_, name) in enumerate(names)}
    for label, rows in sorted(series.items(), key=lambda kv: (kv[1][0].kind != "solver", kv[0])):
        rows.sort(key=lambda t: t.n)
        first = rows[0]
        med = [t.median * 1e3 for t in rows]
        err = [[(t.median - t.q1) * 1e3 for t in rows], [(t.q3 - t.median) * 1e3 for t in rows]]
        if first.kind == "solver":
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
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    save_figure(fig, path, 130)
    return path


def write_report(json_path: Path, out_dir: Path) -> tuple[Path, Path, dict[str, Any] | None]:
    """Write ``out_dir/timing.md`` and ``out_dir/timing.png``; returns them and the target verdict."""
    meta, timings = load_run(json_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    png = figure(timings, out_dir / "timing.png")
    try:
        json_name = str(Path(json_path).resolve().relative_to(out_dir.resolve()))
    except ValueError:
        json_name = str(json_path)
    md = out_dir / "timing.md"
    write_text_atomic(md, markdown(meta, timings, json_name, png.name))
    return md, png, target_verdict(timings)
