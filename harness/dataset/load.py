"""Reading a dataset back: one solver's rows as numpy arrays (after checking every part's hash),
and the summary that ``harness dataset info`` and the end of a build print.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from harness.dataset.schema import DatasetError, schema
from harness.dataset.store import content_hash, incomplete, problem_status, read_manifest, read_part
from harness.problems import Problem, ProblemError, problem_from_stored

#: the columns the summary reads
SUMMARY_COLUMNS = ["horizon", "solver", "status", "success", "verdict", "retried", "solve_time_s"]
#: missing or damaged parts the text summary names one by one
SHOWN = 5


def _first_line(err: BaseException) -> str:
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


def _read_table(path: Path, manifest: dict[str, Any]) -> pa.Table:
    """Every part's rows, each part read once: its hash checked on the bytes that are then parsed."""
    parts = {name: read_part(path, name, info) for name, info in manifest["parts"].items()}
    problems = [f"{name}: {why}" for name, (_, why) in parts.items() if why is not None] + incomplete(
        manifest
    )
    if problems:
        raise DatasetError(
            f"{path}: {problems[0]}" + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")
        )
    expected = schema(with_point_id="points" in manifest["spec"])
    tables = []
    for name, (data, _) in parts.items():
        try:
            table = pq.read_table(pa.BufferReader(data))
        except (OSError, pa.ArrowException) as err:
            raise DatasetError(f"{path}: {name} is not a readable Parquet file: {_first_line(err)}") from None
        if not table.schema.remove_metadata().equals(expected):
            raise DatasetError(f"{path}: {name} does not have the dataset's columns and types")
        tables.append(table)
    return pa.concat_tables(tables)


def _select(columns: list[str]) -> pa.Schema:
    full = schema(with_point_id=True)
    return pa.schema([full.field(c) for c in columns])


def _summary_part(path: Path, name: str, info: dict[str, Any]) -> tuple[pa.Table | None, str | None]:
    """One part's summary columns, or why it cannot be counted (missing, hash, unreadable)."""
    data, reason = read_part(path, name, info)
    if reason is not None:
        return None, reason
    try:
        table = pq.read_table(pa.BufferReader(data), columns=SUMMARY_COLUMNS)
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
        "retried": int(retried.sum()),
        "recovered": int((retried & certified).sum()),
        "solve_time_s": float(seconds.sum()),
        "median_solve_time_s": median,
        "content_hash": content_hash(manifest),
    }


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
    ]
    for name, by_status in summary["failures"].items():
        text = ", ".join(f"{s} {c}" for s, c in sorted(by_status.items())) or "none"
        lines.append(f"failures  {name}: {text}")
        if summary["false_failures"][name]:
            lines.append(
                f"certified {name}: {summary['false_failures'][name]} solve(s) the solver called failed are "
                "certified optima (kept as optimal)"
            )
    lines.append(f"retried   {summary['retried']} ({summary['recovered']} recovered)")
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

    def u0(self) -> dict[int, np.ndarray]:
        """N -> first optimal controls ``(S, n_u)`` (NaN where the solve failed)."""
        return {n: u[:, 0, :] for n, u in self.u.items()}

    @property
    def content_hash(self) -> str:
        return content_hash(self.manifest)


def _matrix(column: pa.ChunkedArray, shape: tuple[int, ...]) -> np.ndarray:
    """A list<list<double>> column -> ``(rows, *shape)``."""
    flat = pc.list_flatten(pc.list_flatten(column))
    return flat.to_numpy().reshape(len(column), *shape)


def load_dataset(
    path: str | Path, solver: str | None = None, problem: str | Problem | None = None
) -> DatasetArrays:
    """One solver's rows (default: the first) as numpy arrays, after checking every part's hash.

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
    table = _read_table(path, manifest)
    table = table.filter(pc.equal(table["solver"], solver)).sort_by(
        [("horizon", "ascending"), ("sample_id", "ascending")]
    )
    try:
        return _arrays(path, manifest, pb, solver, table)
    except (ValueError, pa.ArrowException) as err:  # lists of the wrong length for the problem
        raise DatasetError(f"{path}: rows do not fit problem {pb.name} ({_first_line(err)})") from None


def _arrays(path: Path, manifest: dict, pb: Problem, solver: str, table: pa.Table) -> DatasetArrays:
    horizons = manifest["spec"]["horizons"]
    ids = np.unique(table["sample_id"].to_numpy())
    u, x, cost, success = {}, {}, {}, {}
    for n in horizons:
        rows = table.filter(pc.equal(table["horizon"], n))
        if not np.array_equal(rows["sample_id"].to_numpy(), ids):
            raise DatasetError(f"{path}: horizon {n} does not hold exactly one row per sample")
        ok = pc.equal(rows["verdict"], "optimal").to_numpy(zero_copy_only=False)
        bad = np.where(ok, 1.0, math.nan)
        u[n] = _matrix(rows["u"], (n, pb.n_u)) * bad[:, None, None]
        x[n] = _matrix(rows["x"], (n + 1, pb.n_x)) * bad[:, None, None]
        cost[n] = rows["cost"].to_numpy() * bad
        success[n] = ok
        if n == horizons[0]:
            x0 = pc.list_flatten(rows["x0"]).to_numpy().reshape(len(ids), pb.n_x)
        if n == horizons[-1]:
            ref = _matrix(rows["ref"], (n, pb.n_r))
    return DatasetArrays(path, manifest, pb, solver, ids, x0, ref, list(horizons), u, x, cost, success)
