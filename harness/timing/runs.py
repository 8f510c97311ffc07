"""A pytest-benchmark JSON read and checked: one :class:`Timing` per benchmark, each entry typed.

Everything the timing reports read goes through :func:`load_run`, so a damaged entry (a missing
statistic, a string where a rate belongs, an unknown sweep) is one error naming it, never a row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harness.errors import HarnessError
from harness.io import read_json

#: sweep -> (what is timed, what a size counts, one unit of it), in report order
SWEEPS = {
    "dataset_samples": ("dataset build wall time", "samples", "sample"),
    "verify_states": ("verify wall time", "initial states", "initial state"),
    "train_batch": ("training time per iteration", "batch size", "batch row"),
    "train_width": ("training time per iteration", "network width", "unit of width"),
}
#: the policy-latency sweep: one per backend, from the policy-timing benchmarks
POLICY_SWEEP = "policy_cycles"
#: the extra_info keys each target kind's verdict needs
REQUIRED = {
    "scaling": ("sweep", "sizes", "seconds"),
    "time_to_accuracy": ("variant", "time_to_1pct_s", "time_to_half_pct_s"),
    "dataset_throughput": ("workers", "solver_share"),
    "verify_cache": ("first_s", "second_s", "speedup", "identical"),
    "solver_policy_verify": ("column_selective_s", "identical"),
}
#: what each extra_info value a target reads must be, when present (see harness.timing.report.INFO_TYPES)
TARGET_INFO_TYPES = {
    "sweep": "text", "load_average": "loads|null", "variant": "text", "levers": "object|null",
    "time_to_1pct_s": "positive|null", "time_to_half_pct_s": "positive|null", "budget_s": "positive|null",
    "final_max_eN_percent": "nonnegative|null", "workers": "count", "solver_share": "share",
    "solve_call_share": "share|null", "speedup_vs_1_worker": "positive", "rows_per_s": "positive",
    "solves_per_s_per_core": "positive|null", "first_s": "positive", "second_s": "positive",
    "speedup": "positive", "target_speedup": "positive", "identical": "bool", "target_s": "positive",
    "column_selective_s": "positive", "all_columns_s": "positive", "baseline_column_selective_s": "positive",
}  # fmt: skip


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
    #: 99th percentile and worst case of the per-call time (None when the JSON has neither)
    p99: float | None = None
    worst: float | None = None
    #: calls per round (pytest-benchmark calibrates more than one for very fast calls; then
    #: the p99 and worst case are of round averages)
    iterations: int = 1
    info: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    @property
    def label(self) -> str:
        if self.kind in ("solver", "rti"):
            return f"{self.backend} ({self.start})"
        if self.kind == "wrapper":
            return f"{self.backend} ({self.start}) Python call"
        if self.kind == "wall":
            return f"{self.backend} ({self.start}) wall"
        if self.kind in ("policy", "throughput"):
            return f"rmpc {self.backend}"
        if self.kind == "closed_loop":
            return self.backend
        return self.name

    @property
    def iqr(self) -> float:
        return self.q3 - self.q1


def load_run(path: Path) -> tuple[dict[str, Any], list[Timing]]:
    """``(machine_info + datetime, policies, unavailable; timings)`` from a ``--benchmark-json`` file."""
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("benchmarks"), list):
        raise BenchReportError(f"{path} is not a pytest-benchmark JSON file (no 'benchmarks' list)")
    try:
        timings = _timings(data["benchmarks"])
        validate(timings)
    except (TypeError, ValueError, KeyError, AttributeError) as err:
        raise BenchReportError(
            f"{path}: a benchmark entry is malformed ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(data.get("machine_info", {}), dict):
        raise BenchReportError(f"{path}: machine_info is not an object")
    why = _typed(data.get("machine_info") or {}, MACHINE_TYPES, "machine_info")
    if why:
        raise BenchReportError(f"{path}: {why}")
    if not isinstance(data.get("unavailable") or [], list):
        raise BenchReportError(f"{path}: unavailable is not a list")
    if not timings:
        raise BenchReportError(f"{path} holds no timings (was it run with --benchmark-disable?)")
    meta = dict(data.get("machine_info") or {})
    meta["datetime"] = data.get("datetime", "")
    meta["policies"] = sorted(
        {str(b["extra_info"]["policy"]) for b in data["benchmarks"] if "policy" in b["extra_info"]}
    )
    #: what the run could not time (solvers, kernels), as the timing suite's conftest records it
    meta["unavailable"] = data.get("unavailable") or []
    return meta, timings


def tail_stats(data: Any) -> dict[str, float]:
    """``{"p99": ...}`` of raw per-call timings (pytest-benchmark's stats have no percentile)."""
    values = np.asarray(data, dtype=float).ravel()
    return {"p99": float(np.percentile(values, 99))} if values.size else {}


#: what the closed-loop table needs of each closed-loop benchmark
CLOSED_LOOP_KEYS = ("step_median_s", "step_p99_s", "step_max_s", "L_mean")
#: what each extra_info value the report reads must be, when present: a benchmark that holds
#: anything else is damaged (a string rate, a zero time, a "true" that is not a JSON boolean)
INFO_TYPES = {
    "N": "count", "batch": "count", "certified_rate": "share", "qp_success_rate": "share",
    "max_du_from_optimum": "nonnegative", "step_median_s": "positive", "step_p99_s": "positive",
    "step_max_s": "positive", "L_mean": "finite", "steps": "natural", "states": "natural",
    "failed_steps": "natural", "policy": "text", **TARGET_INFO_TYPES,
}  # fmt: skip
_TYPES = {
    "count": (lambda v: _integer(v) and v >= 1, "an integer >= 1"),
    "natural": (lambda v: _integer(v) and v >= 0, "an integer >= 0"),
    "share": (lambda v: _finite(v) and 0 <= v <= 1, "a number from 0 to 1"),
    "positive": (lambda v: _finite(v) and v > 0, "a positive, finite number"),
    "nonnegative": (lambda v: _finite(v) and v >= 0, "a finite number >= 0"),
    "finite": (lambda v: _finite(v), "a finite number"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "text": (lambda v: isinstance(v, str), "a string"),
    "object": (lambda v: isinstance(v, dict), "an object"),
    "loads": (lambda v: isinstance(v, list) and all(_finite(x) and x >= 0 for x in v), "a list of loads"),
}  # fmt: skip
#: a benchmark's statistics (seconds per call), those every entry has first
STATS_TYPES = {"median": "positive", "q1": "positive", "q3": "positive", "rounds": "count",
               "max": "positive|null", "p99": "positive|null", "iterations": "count"}  # fmt: skip
STATS_REQUIRED = ("median", "q1", "q3", "rounds")
#: the machine information the report prints
MACHINE_TYPES = {
    "cpu_count": "count|null", "versions": "object|null", "cpu": "object|null",
    "load_average": "loads|null", "load_average_before": "loads|null", "load_average_end": "loads|null",
}  # fmt: skip


def _timings(benchmarks: list[Any]) -> list[Timing]:
    """One Timing per benchmark (entries normalised: ``extra_info`` a dict). An entry that is not a
    complete timing (no stats, a median that is missing, zero, negative or not finite...) is a
    ValueError naming it: a damaged entry is never dropped or reported as a time."""
    timings = []
    for i, bench in enumerate(benchmarks):
        if not isinstance(bench, dict):
            raise ValueError(f"benchmarks[{i}] is not an object")
        name = bench.get("name", f"benchmarks[{i}]")
        why = _entry_problem(bench)
        if why:
            raise ValueError(f"benchmark {name!r} is damaged: {why}")
        stats, info = bench["stats"], bench["extra_info"]
        p99 = stats.get("p99")
        if p99 is None and stats.get("data"):  # a JSON written by pytest itself: raw timings kept
            p99 = tail_stats(stats["data"]).get("p99")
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
                rounds=int(stats["rounds"]),
                name=str(bench.get("name", "?")),
                p99=None if p99 is None else float(p99),
                worst=float(stats["max"]) if "max" in stats else None,
                iterations=int(stats.get("iterations", 1)),
                info=dict(info),
            )
        )
    return timings


def _entry_problem(bench: dict[str, Any]) -> str | None:
    """Why a benchmark entry is not a usable timing (None: it is); normalises ``extra_info``."""
    bench["extra_info"] = bench.get("extra_info") or {}
    stats, info = bench.get("stats"), bench["extra_info"]
    if not isinstance(info, dict):
        return "extra_info is not an object"
    if not isinstance(stats, dict):
        return f"it has no timings (stats is {type(stats).__name__}, not an object)"
    missing = [k for k in STATS_REQUIRED if k not in stats]
    if missing:
        return f"stats lacks {', '.join(missing)}"
    why = _typed(stats, STATS_TYPES, "stats")
    if why:
        return why
    if not stats["q1"] <= stats["median"] <= stats["q3"] or (stats.get("max") or math.inf) < stats["median"]:
        return "stats must have q1 <= median <= q3 and median <= max"
    missing = [k for k in CLOSED_LOOP_KEYS if k not in info] if info.get("kind") == "closed_loop" else []
    if missing:
        return f"a closed-loop benchmark needs extra_info.{missing[0]}"
    return _typed(info, INFO_TYPES, "extra_info")


def _typed(values: dict[str, Any], types: dict[str, str], where: str) -> str | None:
    """The first of ``values`` that is not what ``types`` says of it (``kind`` or ``kind|null``)."""
    for key, value in values.items():
        kind, _, nullable = types.get(key, "").partition("|")
        if kind and not (nullable and value is None) and not _TYPES[kind][0](value):
            return f"{where}.{key} must be {_TYPES[kind][1]}, got {value!r}"
    return None


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)




def loglog_fit(sizes: Sequence[float], seconds: Sequence[float]) -> tuple[float, float] | None:
    """``(slope, intercept)`` of ``log(seconds) = slope log(size) + intercept`` (numpy.polyfit);
    None with fewer than two distinct sizes. A slope of 1 is linear in the work."""
    x, y = np.asarray(sizes, dtype=float), np.asarray(seconds, dtype=float)
    if x.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"sizes ({x.size}) and seconds ({y.size}) must be lists of the same length")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(x > 0) and np.all(y > 0)):
        raise ValueError("sizes and seconds must be positive finite numbers")
    if np.unique(x).size < 2:
        return None
    slope, intercept = np.polyfit(np.log(x), np.log(y), 1)
    return float(slope), float(intercept)


def validate(timings: list[Timing]) -> None:
    """Raise ValueError naming the benchmark when an entry of a known kind lacks a key or a fit fails."""
    for t in timings:
        missing = [k for k in REQUIRED.get(t.kind, ()) if k not in t.info]
        if missing:
            raise ValueError(f"{t.name} (kind {t.kind}) lacks {', '.join(missing)}")
        curve = t.info.get("curve") if t.kind == "time_to_accuracy" else None
        if curve and np.asarray(curve, dtype=float).shape[1:] != (2,):
            raise ValueError(f"{t.name}: curve must be [[seconds, max_eN_percent], ...]")
        if t.kind == "scaling":
            if t.info["sweep"] not in SWEEPS:
                raise ValueError(f"{t.name}: unknown sweep {t.info['sweep']!r}; known: {', '.join(SWEEPS)}")
            try:
                loglog_fit(t.info["sizes"], t.info["seconds"])
            except ValueError as err:
                raise ValueError(f"{t.name}: {err}") from None


