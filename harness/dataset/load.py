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
from harness.dataset.store import check_dataset, content_hash, read_manifest
from harness.problems import Problem, get_problem


def _read_table(path: Path, manifest: dict[str, Any], columns: list[str] | None = None) -> pa.Table:
    problems = check_dataset(path)
    if problems:
        raise DatasetError(
            f"{path}: {problems[0]}" + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")
        )
    tables = [pq.read_table(path / name, columns=columns) for name in manifest["parts"]]
    return pa.concat_tables(tables)


def describe(path: str | Path) -> dict[str, Any]:
    """JSON-able summary: rows, failures by status, retries, median solve time per horizon."""
    path = Path(path)
    manifest = read_manifest(path)
    spec = manifest["spec"]
    solvers = [s["name"] for s in spec["solvers"]]
    cols = ["horizon", "solver", "status", "success", "retried", "solve_time_s"]
    tables = [
        pq.read_table(path / name, columns=cols) for name in manifest["parts"] if (path / name).exists()
    ]
    table = pa.concat_tables(tables) if tables else schema().empty_table().select(cols)
    horizon = table["horizon"].to_numpy()
    solver = np.asarray(table["solver"].to_pylist(), dtype=object)
    success = table["success"].to_numpy(zero_copy_only=False)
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
        "solvers": solvers,
        "horizons": spec["horizons"],
        "samples": spec.get("samples", spec.get("points", {}).get("count")),
        "rows": int(table.num_rows),
        "complete": bool(manifest["complete"]),
        "parts": [len(manifest["parts"]), manifest["n_parts"]],
        "failures": {name: dict(Counter(status[(solver == name) & ~success])) for name in solvers},
        "retried": int(retried.sum()),
        "recovered": int((retried & success).sum()),
        "solve_time_s": float(seconds.sum()),
        "median_solve_time_s": median,
        "content_hash": content_hash(manifest),
    }


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as text for people (``harness dataset info`` and the end of a build)."""
    params = ",".join(f"{k}={v:g}" for k, v in summary["problem"]["params"].items())
    done, n_parts = summary["parts"]
    lines = [
        f"dataset   {summary['path']} ({'complete' if summary['complete'] else 'INCOMPLETE'}, "
        f"{done}/{n_parts} parts)",
        f"problem   {summary['problem']['name']}:{params}",
        f"rows      {summary['rows']} ({summary['samples']} samples x {len(summary['horizons'])} horizons "
        f"x {len(summary['solvers'])} solver(s): {', '.join(summary['solvers'])})",
    ]
    for name, by_status in summary["failures"].items():
        text = ", ".join(f"{s} {c}" for s, c in sorted(by_status.items())) or "none"
        lines.append(f"failures  {name}: {text}")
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
    """One solver's rows as arrays; failed solves are NaN in ``u``, ``x``, ``cost`` and False in
    ``success``, so every metric has to exclude them explicitly."""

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


def load_dataset(path: str | Path, solver: str | None = None) -> DatasetArrays:
    """One solver's rows (default: the first) as numpy arrays, after checking every part's hash."""
    path = Path(path)
    manifest = read_manifest(path)
    spec = manifest["spec"]
    names = [s["name"] for s in spec["solvers"]]
    solver = names[0] if solver is None else solver
    if solver not in names:
        raise DatasetError(f"{path} has no rows of solver {solver!r}; it holds {', '.join(names)}")
    pb = get_problem(spec["problem"])
    table = _read_table(path, manifest)
    table = table.filter(pc.equal(table["solver"], solver)).sort_by(
        [("horizon", "ascending"), ("sample_id", "ascending")]
    )
    horizons = spec["horizons"]
    ids = np.unique(table["sample_id"].to_numpy())
    u, x, cost, success = {}, {}, {}, {}
    for n in horizons:
        rows = table.filter(pc.equal(table["horizon"], n))
        if not np.array_equal(rows["sample_id"].to_numpy(), ids):
            raise DatasetError(f"{path}: horizon {n} does not hold exactly one row per sample")
        ok = rows["success"].to_numpy(zero_copy_only=False)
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
