"""Reading a dataset back: one solver's rows as numpy arrays, after the validation that
``harness dataset check`` runs too (:func:`dataset_problems`: hashes, rows against the manifest
and the problem), and the summary that ``harness dataset info`` and the end of a build print.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from harness.dataset.schema import DatasetError, schema
from harness.dataset.store import (
    STARTS_KEY,
    content_hash,
    incomplete,
    part_name,
    problem_status,
    read_manifest,
    read_parquet,
    read_part,
    starts_text,
)
from harness.problems import Problem, ProblemError, problem_from_stored
from harness.solvers.certificate import TOLERANCES
from harness.solvers.starts import GAP_TOL, TIE_TOL, horizon_inconsistencies

#: the columns the summary reads
SUMMARY_COLUMNS = [
    "horizon", "solver", "status", "success", "verdict", "retried", "starts", "start_gap",
    "local_optimum", "solve_time_s",
]  # fmt: skip
#: missing or damaged parts the text summary names one by one
SHOWN = 5


def _first_line(err: BaseException) -> str:
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


def dataset_problems(
    path: Path, manifest: dict[str, Any], pb: Problem | None
) -> tuple[list[str], list[pa.Table]]:
    """Every reason the dataset's rows are not what its manifest says, and the intact parts' tables:
    the one validation :func:`load_dataset` (so verify and training) and :func:`check_dataset` share.

    Each part is read once, its hash checked on the bytes that are then parsed; its rows must be
    exactly one per (sample, horizon, solver) of the manifest's spec, with its counts. With the
    problem ``pb``, every row must fit its dimensions, share its sample's initial state and
    reference, and every certified row must be the problem's: states the rollout of its controls
    from x0, its cost the problem's cost, its controls inside the bounds (so data of another
    problem, or rows edited with their hash recomputed, are refused).
    """
    expected = schema(with_point_id="points" in manifest["spec"])
    problems, tables = [], []
    for name, info in manifest["parts"].items():
        data, why = read_part(path, name, info)
        if why is None:
            try:
                table = read_parquet(data)
            except (OSError, pa.ArrowException) as err:
                why = f"not a readable Parquet file ({_first_line(err)})"
        if why is None and not table.schema.remove_metadata().equals(expected):
            why = "does not have the dataset's columns and types"
        why = why or _rows_problem(table, info, manifest["spec"]) or _search_problem(table, manifest["spec"])
        if why:
            problems.append(f"{name}: {why}")
        else:
            tables.append(table)
    mismatch = _problem_mismatch(pa.concat_tables(tables), pb) if tables and pb is not None else None
    if mismatch:  # checked on every part at once (a part's table is small, the calls are not)
        sample, n, why = mismatch
        part = part_name(sample // manifest["spec"]["part_size"])
        problems.append(f"{part}: sample {sample}, horizon {n}: {why}")
    return problems + incomplete(manifest), tables


def _rows_problem(table: pa.Table, info: dict[str, Any], spec: dict[str, Any]) -> str | None:
    """Why a part's rows are not one per (sample, horizon, solver) with the manifest's counts."""
    horizons, solvers = spec["horizons"], [s["name"] for s in spec["solvers"]]
    first, last = info["samples"]
    if table.num_rows != info["rows"]:
        return f"holds {table.num_rows} rows, but the manifest says {info['rows']}"
    ids = table["sample_id"].to_numpy()
    outside = ids[(ids < first) | (ids > last)]
    if outside.size:
        return f"holds sample {outside[0]}, outside the part's samples {first}..{last}"
    for what, listed in (("horizon", horizons), ("solver", solvers)):
        extra = sorted(set(table[what].to_pylist()) - set(listed))
        if extra:
            return f"holds rows of {what} {extra[0]!r}, which spec.{what}s does not list"
    grid = np.zeros((last - first + 1, len(horizons), len(solvers)), dtype=int)
    at_n, at_s = {n: i for i, n in enumerate(horizons)}, {s: i for i, s in enumerate(solvers)}
    np.add.at(grid, (ids - first, [at_n[n] for n in table["horizon"].to_pylist()],
                     [at_s[s] for s in table["solver"].to_pylist()]), 1)  # fmt: skip
    if np.any(grid != 1):
        k, i, j = np.argwhere(grid != 1)[0]
        count = "no row" if grid[k, i, j] == 0 else f"{grid[k, i, j]} rows"
        return f"has {count} for sample {first + k}, horizon {horizons[i]}, solver {solvers[j]!r}"
    failures = int(pc.sum(pc.not_equal(table["verdict"], "optimal").cast(pa.int64())).as_py() or 0)
    if failures != info["failures"]:
        return f"holds {failures} failed rows, but the manifest's failures say {info['failures']}"
    return None


def _search_problem(table: pa.Table, spec: dict[str, Any]) -> str | None:
    """Why a part's record of how its rows were found is not the spec's or not possible: the starts
    it was built from (its metadata), and each row's ``starts`` (>= 1, and >= 1 + the random draws
    of an exhaustive search), ``start`` (named), ``start_gap`` (NaN, or finite and not below
    -:data:`~harness.solvers.starts.TIE_TOL`) and ``local_optimum`` (only on a certified row)."""
    stored = (table.schema.metadata or {}).get(STARTS_KEY)
    if stored != starts_text(spec["starts"]):
        said = "no record" if stored is None else stored.decode(errors="replace")
        claimed = starts_text(spec["starts"]).decode()
        return f"its rows were found from starts {said}, but spec.starts says {claimed}"
    starts = table["starts"].to_numpy()
    least = 1 + (spec["starts"]["random"] if spec["starts"]["exhaustive"] else 0)
    if np.any(starts < least):
        return f"a row records {int(starts.min())} starts, fewer than spec.starts allows ({least})"
    names = table["start"].to_pylist()
    if any(not isinstance(n, str) or not n for n in names):
        return "a row does not name the start that found it"
    gap = table["start_gap"].to_numpy(zero_copy_only=False)
    if np.any(np.isinf(gap) | (gap < -TIE_TOL)):
        return "a row's start_gap is infinite or negative (the kept solution is the best of its starts)"
    local = table["local_optimum"].to_numpy(zero_copy_only=False)
    if np.any(local & ~pc.equal(table["verdict"], "optimal").to_numpy(zero_copy_only=False)):
        return "a row that is not certified is flagged as a local optimum"
    return None


def _problem_mismatch(table: pa.Table, pb: Problem) -> tuple[int, int, str] | None:
    """The first sample and horizon whose row is not ``pb``'s, and why: shapes, one x0 and reference
    per sample, and every certified row's rollout, cost and bounds (within :data:`ROW_RTOL`, far
    below a real difference); None when every row is."""
    rows = {}
    for n in sorted(set(table["horizon"].to_pylist())):
        t = table.filter(pc.equal(table["horizon"], n))
        try:
            rows[n] = _Rows.of(t, n, pb)
        except ValueError as err:
            return int(t["sample_id"][0].as_py()), n, f"rows do not fit problem {pb.name} ({err})"
    longest = rows[max(rows)]  # every sample's x0 and reference, at index sample id - first
    first, count = int(longest.ids.min()), int(longest.ids.max() - longest.ids.min() + 1)
    x0_of, ref_of = np.empty((count, pb.n_x)), np.empty((count, max(rows), pb.n_r))
    x0_of[longest.ids - first], ref_of[longest.ids - first] = longest.x0, longest.ref
    slack = 10 * TOLERANCES["primal_infeasibility"]
    low, high = pb.u_min - slack * (1 + abs(pb.u_min)), pb.u_max + slack * (1 + abs(pb.u_max))
    for n, r in rows.items():
        finite = np.all(np.isfinite(r.x0), axis=1) & np.all(np.isfinite(r.ref), axis=(1, 2))
        same = np.all(r.x0 == x0_of[r.ids - first], axis=1)
        same &= np.all(r.ref == ref_of[r.ids - first, :n], axis=(1, 2))
        ok, name = r.ok, pb.name
        x, u, ids = r.x[ok], r.u[ok], r.ids[ok]
        rolled, cost = pb.rollout(r.x0[ok], u), pb.trajectory_cost(x, u, r.ref[ok])
        usable = np.all(np.isfinite(x), axis=(1, 2)) & np.all(np.isfinite(u), axis=(1, 2))
        usable &= np.isfinite(r.cost[ok])
        checks = (
            (~finite, r.ids, "x0 or ref is not finite"),
            (~same, r.ids, "x0 or ref differs from the sample's other rows"),
            (~usable, ids, "a certified row's u, x or cost is not finite"),
            (~_close(x, rolled, (1, 2)), ids, f"x is not the rollout of u by {name}'s dynamics"),
            (~_close(r.cost[ok], cost, ()), ids, f"the cost is not {name}'s cost"),
            (np.any((u < low) | (u > high), axis=(1, 2)), ids, f"u leaves {name}'s control bounds"),
        )
        for bad, of, why in checks:
            if bad.any():
                return int(of[bad][0]), n, why
    return None


@dataclass
class _Rows:
    """One horizon's rows as arrays of the problem's shapes."""

    ids: np.ndarray
    x0: np.ndarray
    ref: np.ndarray
    u: np.ndarray
    x: np.ndarray
    cost: np.ndarray
    ok: np.ndarray  # certified optimal

    @classmethod
    def of(cls, t: pa.Table, n: int, pb: Problem) -> _Rows:
        return cls(
            t["sample_id"].to_numpy(),
            _lists(t, "x0", (pb.n_x,)),
            _lists(t, "ref", (n, pb.n_r)),
            _lists(t, "u", (n, pb.n_u)),
            _lists(t, "x", (n + 1, pb.n_x)),
            t["cost"].to_numpy(),
            pc.equal(t["verdict"], "optimal").to_numpy(zero_copy_only=False),
        )


#: a certified row must agree with the problem's own rollout and cost to this relative tolerance
ROW_RTOL = 1e-8


def _close(a: np.ndarray, b: np.ndarray, axis: tuple[int, ...]) -> np.ndarray:
    return np.all(np.abs(a - b) <= ROW_RTOL * (1.0 + np.abs(b)), axis=axis)


def _lists(table: pa.Table, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A (nested) list column -> ``(rows, *shape)``; ValueError unless every list has exactly that
    shape (a reshape alone would accept ragged lists of the right total length)."""
    values = table[name].combine_chunks()
    for size in shape:
        lengths = pc.list_value_length(values)
        if lengths.null_count or not pc.all(pc.equal(lengths, size)).as_py():
            raise ValueError(f"{name} is not {'x'.join(map(str, shape))} in every row")
        values = pc.list_flatten(values)
    return values.to_numpy(zero_copy_only=False).reshape(table.num_rows, *shape)


def _select(columns: list[str]) -> pa.Schema:
    full = schema(with_point_id=True)
    return pa.schema([full.field(c) for c in columns])


def _summary_part(path: Path, name: str, info: dict[str, Any]) -> tuple[pa.Table | None, str | None]:
    """One part's summary columns, or why it cannot be counted (missing, hash, unreadable)."""
    data, reason = read_part(path, name, info)
    if reason is not None:
        return None, reason
    try:
        table = read_parquet(data, columns=SUMMARY_COLUMNS)
    except (OSError, pa.ArrowException) as err:
        return None, f"not a readable Parquet file ({_first_line(err)})"
    if not table.schema.remove_metadata().equals(_select(SUMMARY_COLUMNS)) or table.num_rows != info["rows"]:
        return None, "columns or row count do not match the manifest"
    return table, None


def describe(path: str | Path, problem: str | Problem | None = None) -> dict[str, Any]:
    """JSON-able summary: rows, failures by verdict (status), retries, median solve time per horizon.

    Every listed part is re-hashed while it is read (about a fifth of the time reading it
    takes), so ``missing_parts`` and ``damaged_parts`` (part -> reason) are what
    :func:`~harness.dataset.store.check_dataset` would find; ``complete`` is true only when
    every part is listed, present and intact. The counts cover the intact parts only.
    ``problem_error`` says why the data's problem cannot be loaded (``None``: it can; an
    import-path problem needs ``problem``, the one the user names). Raises
    :class:`DatasetError` only when ``path`` is not a dataset (no or a malformed manifest).
    """
    path = Path(path)
    manifest = read_manifest(path)
    spec = manifest["spec"]
    solvers = [s["name"] for s in spec["solvers"]]
    tables, missing, damaged = [], [], {}
    for name, info in manifest["parts"].items():
        table, reason = _summary_part(path, name, info)
        if reason == "missing":
            missing.append(name)
        elif reason is not None:
            damaged[name] = reason
        else:
            tables.append(table)
    table = pa.concat_tables(tables) if tables else _select(SUMMARY_COLUMNS).empty_table()
    horizon = table["horizon"].to_numpy()
    solver = np.asarray(table["solver"].to_pylist(), dtype=object)
    certified = np.asarray(table["verdict"].to_pylist(), dtype=object) == "optimal"
    said = table["success"].to_numpy(zero_copy_only=False)
    verdicts = np.asarray(table["verdict"].to_pylist(), dtype=object)
    status = np.asarray(table["status"].to_pylist(), dtype=object)
    seconds = table["solve_time_s"].to_numpy()
    retried = table["retried"].to_numpy(zero_copy_only=False)
    gap = table["start_gap"].to_numpy(zero_copy_only=False)
    local = table["local_optimum"].to_numpy(zero_copy_only=False)
    median = {
        name: {
            int(n): float(np.median(seconds[(solver == name) & (horizon == n)]))
            for n in spec["horizons"]
            if np.any((solver == name) & (horizon == n))
        }
        for name in solvers
    }
    return {
        "path": str(path),
        "problem": spec["problem"],
        "problem_error": problem_status(manifest, problem, source=str(path)),
        "solvers": solvers,
        "horizons": spec["horizons"],
        "samples": spec.get("samples", spec.get("points", {}).get("count")),
        "rows": int(table.num_rows),
        "complete": bool(manifest["complete"]) and not missing and not damaged,
        "parts": [len(manifest["parts"]), manifest["n_parts"]],
        "missing_parts": missing,
        "damaged_parts": damaged,
        "failures": {
            name: dict(Counter(f"{v} ({s})" for v, s in zip(verdicts[pick], status[pick], strict=True)))
            for name in solvers
            for pick in [(solver == name) & ~certified]
        },
        "false_failures": {name: int(np.sum((solver == name) & certified & ~said)) for name in solvers},
        "local_optima": {name: int(np.sum((solver == name) & certified & local)) for name in solvers},
        "improved_by_starts": {
            name: {"rows": int(np.sum(pick)), "largest_gap": float(np.max(gap[pick])) if pick.any() else None}
            for name in solvers
            for pick in [(solver == name) & certified & (np.nan_to_num(gap) > GAP_TOL)]
        },
        "retried": int(retried.sum()),
        "starts": int(table["starts"].to_numpy().sum()),
        "starts_spec": spec["starts"],
        "recovered": int((retried & certified).sum()),
        "solve_time_s": float(seconds.sum()),
        "median_solve_time_s": median,
        "content_hash": content_hash(manifest),
    }


def _starts_text(spec: dict[str, Any]) -> str:
    """What ``spec.starts`` means, in words."""
    text = "every structured start" if spec["exhaustive"] else "the starts tried until one was certified"
    return text + (f" and {spec['random']} random ones" if spec["random"] else "")


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as text for people (``harness dataset info`` and the end of a build)."""
    params = ",".join(f"{k}={v:g}" for k, v in summary["problem"].get("params", {}).items())
    done, n_parts = summary["parts"]
    missing, damaged = summary.get("missing_parts", []), summary.get("damaged_parts", {})
    state = "complete" if summary["complete"] else "INCOMPLETE"
    state += "".join(
        f", {len(bad)} part{'s' if len(bad) > 1 else ''} {what}"
        for bad, what in ((missing, "MISSING"), (damaged, "DAMAGED"))
        if bad
    )
    lines = [
        f"dataset   {summary['path']} ({state}; {done}/{n_parts} parts listed)",
        *(f"MISSING   {name}" for name in missing[:SHOWN]),
        *(f"DAMAGED   {name}: {why}" for name, why in list(damaged.items())[:SHOWN]),
    ]
    hidden = max(0, len(missing) - SHOWN) + max(0, len(damaged) - SHOWN)
    if hidden:
        lines.append(f"          ... and {hidden} more (harness dataset check lists them all)")
    if missing or damaged:
        lines.append(
            "          the counts below cover the intact parts only; rerun the build to redo the rest"
        )
    lines += [
        f"problem   {summary['problem']['name']}:{params}",
        *([f"NOTE      {summary['problem_error']}"] if summary.get("problem_error") else []),
        f"rows      {summary['rows']} ({summary['samples']} samples x {len(summary['horizons'])} horizons "
        f"x {len(summary['solvers'])} solver(s): {', '.join(summary['solvers'])})",
        f"labels    certified locally optimal: the best of {_starts_text(summary['starts_spec'])} per row",
    ]
    for name, by_status in summary["failures"].items():
        text = ", ".join(f"{s} {c}" for s, c in sorted(by_status.items())) or "none"
        lines.append(f"failures  {name}: {text}")
        if summary["false_failures"][name]:
            lines.append(
                f"certified {name}: {summary['false_failures'][name]} solve(s) the solver called failed are "
                "certified locally optimal (kept as optimal)"
            )
    for name, count in summary["local_optima"].items():
        better = summary["improved_by_starts"][name]
        lines.append(
            f"local optima {name}: {count} certified row(s) beaten by a neighbouring horizon's solution "
            "(not used for training or scoring)"
            if count
            else f"local optima {name}: none found"
        )
        if better["rows"]:
            lines.append(
                f"starts    {name}: {better['rows']} label(s) better than their first start's local optimum "
                f"(by up to {better['largest_gap']:.2e} relative)"
            )
    lines.append(
        f"retried   {summary['retried']} ({summary['recovered']} recovered); "
        f"{summary['starts']} starts solved"
    )
    lines.append(f"solver time {summary['solve_time_s']:.2f} s; hash {summary['content_hash'][:16]}")
    lines.append("median solve time [ms] per horizon:")
    lines.append("  N " + "".join(f"{name:>12}" for name in summary["solvers"]))
    for n in summary["horizons"]:
        cells = [summary["median_solve_time_s"][name].get(n) for name in summary["solvers"]]
        lines.append(f"{n:>3} " + "".join(f"{'-' if c is None else f'{c * 1e3:.3f}':>12}" for c in cells))
    return "\n".join(lines)


@dataclass
class DatasetArrays:
    """One solver's rows as arrays; solves not certified optimal (whatever the solver said) are NaN
    in ``u``, ``x``, ``cost`` and False in ``success``, so every metric has to exclude them explicitly."""

    path: Path
    manifest: dict
    problem: Problem
    solver: str
    sample_id: np.ndarray
    x0: np.ndarray
    ref: np.ndarray
    horizons: list[int]
    u: dict[int, np.ndarray]
    x: dict[int, np.ndarray]
    cost: dict[int, np.ndarray]
    success: dict[int, np.ndarray]
    #: N -> certified rows flagged as local optima (excluded from ``success`` unless kept)
    local_optimum: dict[int, np.ndarray] = dataclasses.field(default_factory=dict)

    def u0(self) -> dict[int, np.ndarray]:
        """N -> first optimal controls ``(S, n_u)`` (NaN where the solve failed)."""
        return {n: u[:, 0, :] for n, u in self.u.items()}

    @property
    def content_hash(self) -> str:
        return content_hash(self.manifest)


def load_dataset(
    path: str | Path, solver: str | None = None, problem: str | Problem | None = None
) -> DatasetArrays:
    """One solver's rows (default: the first) as numpy arrays, after :func:`dataset_problems` found
    nothing wrong (every part's hash, its rows against the manifest and the problem).

    A registered problem is built from the manifest. A problem known only by import path
    (``package.module:Class``) is never imported because a manifest says so: name it as
    ``problem`` (the spec string or a Problem object; the manifest's spec must be its spec),
    e.g. ``load_dataset(path, problem="examples.double_integrator:DoubleIntegrator")``.
    """
    path = Path(path)
    manifest = read_manifest(path)
    spec = manifest["spec"]
    names = [s["name"] for s in spec["solvers"]]
    solver = names[0] if solver is None else solver
    if solver not in names:
        raise DatasetError(f"{path} has no rows of solver {solver!r}; it holds {', '.join(names)}")
    try:
        pb = problem_from_stored(spec["problem"], problem, source=str(path))
    except ProblemError as err:
        raise DatasetError(str(err)) from None
    problems, tables = dataset_problems(path, manifest, pb)
    if problems:
        more = f" (and {len(problems) - 1} more: harness dataset check lists them)" if problems[1:] else ""
        raise DatasetError(f"{path}: {problems[0]}{more}")
    table = pa.concat_tables(tables)
    table = table.filter(pc.equal(table["solver"], solver)).sort_by(
        [("horizon", "ascending"), ("sample_id", "ascending")]
    )
    return _arrays(path, manifest, pb, solver, table)


def check_dataset(path: str | Path, problem: Any = None) -> list[str]:
    """What :func:`load_dataset` would refuse, one message each: missing or corrupt parts, rows that
    are not what the manifest or the problem says, an incomplete build, and a problem that cannot
    be loaded (not registered here, or an import path the user did not name as ``problem``, a
    spec string or a Problem). Empty = intact and usable. A missing or malformed manifest raises
    :class:`DatasetError`."""
    path = Path(path)
    manifest = read_manifest(path)
    try:
        pb = problem_from_stored(manifest["spec"]["problem"], problem, source=str(path))
        status = []
    except ProblemError as err:
        pb, status = None, [f"problem: {err}"]
    problems, tables = dataset_problems(path, manifest, pb)
    if problems or pb is None:
        return problems + status
    return [f"local optimum: {line}" for line in local_optima(path, manifest, pb, pa.concat_tables(tables))]


def local_optima(path: Path, manifest: dict, pb: Problem, table: pa.Table) -> list[str]:
    """Every certified row a neighbouring horizon's solution beats (recomputed from the rows, not
    read from their ``local_optimum`` flag), one line each."""
    lines = []
    for name in [s["name"] for s in manifest["spec"]["solvers"]]:
        mine = table.filter(pc.equal(table["solver"], name)).sort_by(
            [("horizon", "ascending"), ("sample_id", "ascending")]
        )
        data = _arrays(path, manifest, pb, name, mine, keep_local=True)
        found = horizon_inconsistencies(pb, data.x0, data.ref, data.u, data.cost)
        beaten = {(inc.index, inc.horizon) for inc in found}
        part = manifest["spec"]["part_size"]
        for inc in found:
            sid = int(data.sample_id[inc.index])
            lines.append(
                f"sample {sid}, horizon {inc.horizon}, solver {name!r}: V = {inc.cost:.9g} but the "
                f"horizon-{inc.source} solution gives {inc.bound:.9g} (gap {inc.gap:.2e}); delete "
                f"{part_name(sid // part)} and rerun the build to re-solve it"
            )
        for n, flags in data.local_optimum.items():
            for k in np.flatnonzero(flags):
                if (int(k), n) not in beaten:
                    lines.append(
                        f"sample {int(data.sample_id[k])}, horizon {n}, solver {name!r}: flagged as a local "
                        "optimum, but no neighbouring horizon's solution beats it"
                    )
    return lines


def _arrays(
    path: Path, manifest: dict, pb: Problem, solver: str, table: pa.Table, keep_local: bool = False
) -> DatasetArrays:
    """The validated rows of one solver as arrays: failed solves NaN, and (unless ``keep_local``)
    local optima too: rows flagged so, and rows a neighbouring horizon's solution beats (computed
    here as well: a label is only used if it is no worse than its neighbours say)."""
    horizons = manifest["spec"]["horizons"]
    ids = np.unique(table["sample_id"].to_numpy())
    u, x, cost, success, local = {}, {}, {}, {}, {}
    for n in horizons:
        rows = table.filter(pc.equal(table["horizon"], n))
        success[n] = pc.equal(rows["verdict"], "optimal").to_numpy(zero_copy_only=False)
        local[n] = success[n] & rows["local_optimum"].to_numpy(zero_copy_only=False)
        bad = np.where(success[n], 1.0, math.nan)
        u[n] = _lists(rows, "u", (n, pb.n_u)) * bad[:, None, None]
        x[n] = _lists(rows, "x", (n + 1, pb.n_x)) * bad[:, None, None]
        cost[n] = rows["cost"].to_numpy() * bad
        if n == horizons[0]:
            x0 = _lists(rows, "x0", (pb.n_x,))
        if n == horizons[-1]:
            ref = _lists(rows, "ref", (n, pb.n_r))
    if not keep_local:  # a certified label another horizon's solution beats is a wrong label
        for inc in horizon_inconsistencies(pb, x0, ref, u, cost):
            local[inc.horizon][inc.index] = True
        for n in horizons:
            success[n] = success[n] & ~local[n]
            u[n][local[n]], x[n][local[n]], cost[n][local[n]] = math.nan, math.nan, math.nan
    return DatasetArrays(path, manifest, pb, solver, ids, x0, ref, list(horizons), u, x, cost, success, local)
