"""Datasets of exact optimal controls: build (resumable, parallel), load, describe, check.

A dataset is a directory with ``dataset.json`` and Parquet part files under ``parts/``
(``parts/part-00000.parquet``, ...; pandas, polars, DuckDB and Dask read that folder, or the
glob ``parts/*.parquet``, directly). Part ``k`` holds
samples ``[k P, (k+1) P)`` (``P`` = ``part_size``), one row per (sample, horizon, solver):

=============  =========================  ==================================================
column         type                       meaning
=============  =========================  ==================================================
sample_id      int64                      sample index (``--points``: 0-based line index)
point_id       string (``--points`` only) the line's ``id`` (null when absent)
horizon        int32                      N
solver         string                     solver name
x0             list<double> (n_x)         initial state
ref            list<list<double>> (N,n_r) r_1..r_N of this N-step problem
u              list<list<double>> (N,n_u) the full optimal sequence u_0..u_{N-1}
x              list<list<double>> (N+1,n_x) its model rollout x_0..x_N
cost           double                     V = sum of the problem's stage costs
status         string                     the solver's return status
success        bool                       the solver's verdict (failed rows are kept)
retried        bool                       the first attempt failed and was retried once
iterations     int32                      solver iterations (of the kept attempt)
solve_time_s   double                     time inside solver calls, both attempts
=============  =========================  ==================================================

Parts are written by the client only, atomically (temporary name, fsync, rename), and the
manifest is rewritten the same way after each part, so a build killed at any moment resumes
with the same command and ends with exactly the rows of an uninterrupted build.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import math
import os
import platform
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Executor
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from harness.cliutil import BadInput, read_jsonl
from harness.parallel import cached_solver, executor, run_tasks
from harness.problems import Problem, ProblemError, get_problem
from harness.sampling import make_sampler
from harness.versions import package_versions
from solvers import Solution, Solver, SolverError
from solvers.casadi_nlp import parse_option_value

log = logging.getLogger(__name__)

MANIFEST = "dataset.json"
FORMAT = "rmpc-harness-dataset/1"
DEFAULT_PART_SIZE = 25
_VERSIONED = ("rmpc-harness", "numpy", "casadi", "pyarrow", "scipy", "torch")


class DatasetError(ValueError):
    """A dataset that is missing, corrupt, incomplete, or was built with another spec."""


def schema(with_point_id: bool = False) -> pa.Schema:
    """The part files' Arrow schema (fixed, so every part and every reader agrees)."""
    matrix = pa.list_(pa.list_(pa.float64()))
    fields = [pa.field("sample_id", pa.int64())]
    if with_point_id:
        fields.append(pa.field("point_id", pa.string()))
    fields += [
        pa.field("horizon", pa.int32()),
        pa.field("solver", pa.string()),
        pa.field("x0", pa.list_(pa.float64())),
        pa.field("ref", matrix),
        pa.field("u", matrix),
        pa.field("x", matrix),
        pa.field("cost", pa.float64()),
        pa.field("status", pa.string()),
        pa.field("success", pa.bool_()),
        pa.field("retried", pa.bool_()),
        pa.field("iterations", pa.int32()),
        pa.field("solve_time_s", pa.float64()),
    ]
    return pa.schema(fields)


# -- points ---------------------------------------------------------------------------------------
@dataclass
class Points:
    """Where to solve: ``sample_id (S,)``, ``x0 (S, n_x)``, ``ref (S, R, n_r)``, optional ids."""

    sample_id: np.ndarray
    x0: np.ndarray
    ref: np.ndarray
    point_id: list[str | None] | None = None

    def part(self, lo: int, hi: int) -> dict[str, Any]:
        return {
            "sample_id": self.sample_id[lo:hi].tolist(),
            "point_id": None if self.point_id is None else self.point_id[lo:hi],
            "x0": self.x0[lo:hi],
            "ref": self.ref[lo:hi],
        }


def read_points(path: str | Path, problem: Problem, max_horizon: int) -> Points:
    """Points from JSON Lines (``x0``, ``ref``, optional ``id``); any bad line refuses the file."""
    ids, pids, x0s, refs, errors = [], [], [], [], []
    try:
        for number, obj, error in read_jsonl(Path(path)):
            try:
                if error:
                    raise ProblemError(error)
                if "x0" not in obj or "ref" not in obj:
                    raise ProblemError("needs keys x0 and ref")
                x0, ref = problem.check_point(obj["x0"], obj["ref"], max_horizon)
            except (ProblemError, TypeError, ValueError) as err:
                errors.append(f"{path}:{number}: {err}")
                continue
            ids.append(number - 1)
            pids.append(None if obj.get("id") is None else str(obj["id"]))
            x0s.append(x0)
            refs.append(ref[:max_horizon])
    except BadInput as err:
        raise DatasetError(err.message) from None
    if errors:
        more = f" (and {len(errors) - 1} more bad lines)" if len(errors) > 1 else ""
        raise DatasetError(errors[0] + more)
    if not ids:
        raise DatasetError(f"{path}: no points")
    return Points(np.array(ids, dtype=np.int64), np.stack(x0s), np.stack(refs), pids)


# -- the worker's side ------------------------------------------------------------------------------
def _guess(u: np.ndarray) -> Solution:
    """A control sequence packaged as a warm start."""
    return Solution(
        u=u, x=np.empty((0,)), cost=math.nan, status="guess", success=False, iterations=0, solve_time_s=0.0
    )


def _attempt(
    solver: Solver, x0: np.ndarray, ref: np.ndarray, n: int, warm: Solution | None, pb: Problem
) -> Solution:
    """One solve; an error inside the solver becomes a failed, all-NaN solution (kept, counted)."""
    try:
        return solver.solve(x0, ref, n, warm)
    except SolverError as err:
        log.warning("solve failed: %s", err)
        nan = np.full((n, pb.n_u), math.nan)
        return Solution(nan, np.full((n + 1, pb.n_x), math.nan), math.nan, "solver_error", False, -1, 0.0)


def solve_with_retry(
    solver: Solver, pb: Problem, x0: np.ndarray, ref: np.ndarray, n: int, previous: Solution | None
) -> tuple[Solution, bool, float]:
    """Cold start; on failure one retry from another guess (the last horizon's optimum, or mid-bound).

    Returns the kept solution (the retry if it succeeded), whether it was retried, and the
    time spent inside both solver calls.
    """
    first = _attempt(solver, x0, ref, n, None, pb)
    if first.success:
        return first, False, first.solve_time_s
    warm = previous if previous is not None else _guess(np.tile(0.5 * pb.u_max, (n, 1)))
    second = _attempt(solver, x0, ref, n, warm, pb)
    return (second if second.success else first), True, first.solve_time_s + second.solve_time_s


def solve_part(task: dict[str, Any]) -> list[dict[str, Any]]:
    """Every horizon and solver for one part's points -> rows (runs in a worker)."""
    pb = get_problem(task["problem"])
    solvers = [(name, cached_solver(task["problem"], name, opts)) for name, opts in task["solvers"]]
    rows = []
    for k, sample_id in enumerate(task["sample_id"]):
        x0, ref = np.asarray(task["x0"][k]), np.asarray(task["ref"][k])
        for name, solver in solvers:
            previous = None
            for n in task["horizons"]:
                sol, retried, seconds = solve_with_retry(solver, pb, x0, ref, n, previous)
                previous = sol if sol.success else previous
                row = {
                    "sample_id": int(sample_id),
                    "horizon": n,
                    "solver": name,
                    "x0": x0.tolist(),
                    "ref": ref[:n].tolist(),
                    "u": sol.u.tolist(),
                    "x": sol.x.tolist(),
                    "cost": float(sol.cost),
                    "status": sol.status,
                    "success": bool(sol.success),
                    "retried": retried,
                    "iterations": int(sol.iterations),
                    "solve_time_s": float(seconds),
                }
                if task["point_id"] is not None:
                    row["point_id"] = task["point_id"][k]
                rows.append(row)
    return rows


# -- files ---------------------------------------------------------------------------------------------
def _write_atomic(path: Path, data: bytes) -> None:
    """Temporary file in the same directory, fsync, rename over ``path``, fsync the directory."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


#: parts live in their own folder so that ``pandas.read_parquet(DIR / "parts")`` and friends read it
PARTS = "parts"


def part_name(k: int) -> str:
    """Part ``k``'s path relative to the dataset directory (the manifest's key)."""
    return f"{PARTS}/part-{k:05d}.parquet"


def read_manifest(path: str | Path) -> dict[str, Any]:
    file = Path(path) / MANIFEST
    try:
        return json.loads(file.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path} is not a dataset (no {MANIFEST})") from None
    except (OSError, ValueError) as err:
        raise DatasetError(f"cannot read {file}: {err}") from None


def _write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    parts = manifest["parts"]
    manifest["rows"] = sum(p["rows"] for p in parts.values())
    manifest["complete"] = len(parts) == manifest["n_parts"]
    manifest["updated"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    _write_atomic(path / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())


def versions() -> dict[str, str]:
    return {"python": platform.python_version(), **package_versions(_VERSIONED)}


def _spec_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [
        f"{k}: {json.dumps(old.get(k))} (on disk) vs {json.dumps(new.get(k))}"
        for k in keys
        if old.get(k) != new.get(k)
    ]


def _open_dataset(out: Path, spec: dict[str, Any], n_parts: int, points_path: str | None) -> dict[str, Any]:
    """The existing manifest if its spec matches (else :class:`DatasetError`), or a new one."""
    if (out / MANIFEST).exists():
        manifest = read_manifest(out)
        diff = _spec_differences(manifest["spec"], spec)
        if diff:
            raise DatasetError(
                f"{out} holds a dataset built with a different spec ({'; '.join(diff)}); "
                "rerun the original command to resume it, or choose another --out"
            )
        if manifest.get("versions") != versions():
            log.warning("resuming %s with other package versions than it was started with", out)
        return manifest
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} exists, is not empty and holds no {MANIFEST}; choose another --out")
    (out / PARTS).mkdir(parents=True, exist_ok=True)
    manifest = {
        "format": FORMAT,
        "spec": spec,
        "points_path": points_path,
        "versions": versions(),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "n_parts": n_parts,
        "parts": {},
    }
    _write_manifest(out, manifest)
    return manifest


@contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    """One build per directory at a time: a lock the kernel drops when the process dies."""
    fd = os.open(out / PARTS, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetError(f"another build is writing to {out}; wait for it or stop it") from None
        yield
    finally:
        os.close(fd)


def _part_summary(table: pa.Table, lo_hi: tuple[int, int], digest: str) -> dict[str, Any]:
    return {
        "sha256": digest,
        "rows": table.num_rows,
        "samples": list(lo_hi),
        "failures": int(table.num_rows - pc.sum(table["success"].cast(pa.int64())).as_py()),
    }


def _reconcile(out: Path, manifest: dict[str, Any], expected: dict[int, tuple[int, int, int]]) -> None:
    """Make the manifest list exactly the good parts on disk after a crash.

    ``expected`` maps part ``k`` -> ``(first sample id, last sample id, rows)``. Stale
    temporary files go; a listed part whose hash does not match is redone; a complete
    part renamed into place just before a kill (not yet listed) is adopted.
    """
    for tmp in (out / PARTS).glob(".part-*.tmp"):
        tmp.unlink()
    parts = manifest["parts"]
    for k, (first, last, rows) in expected.items():
        name, file = part_name(k), out / part_name(k)
        if name in parts:
            if file.exists() and _sha256(file) == parts[name]["sha256"]:
                continue
            log.warning("%s is missing or does not match its hash; solving it again", file)
            del parts[name]
        elif file.exists():
            try:
                table = pq.read_table(file)
            except (OSError, pa.ArrowException):
                table = None
            ids = None if table is None else table["sample_id"].to_numpy()
            if table is not None and table.num_rows == rows and (ids.min(), ids.max()) == (first, last):
                parts[name] = _part_summary(table, (first, last), _sha256(file))
                log.info("adopted %s (written before the manifest was updated)", file)
    _write_manifest(out, manifest)


# -- build -----------------------------------------------------------------------------------------------
def build_dataset(
    out: str | Path,
    problem: str | dict | Problem = "vehicle",
    solvers: Sequence[str] = ("ipopt",),
    horizons: Iterable[int] = range(1, 16),
    samples: int | None = None,
    seed: int = 0,
    sampler: str | Path | dict | None = None,
    points: str | Path | None = None,
    solver_options: dict[str, Any] | None = None,
    part_size: int = DEFAULT_PART_SIZE,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    pool: Executor | None = None,
) -> dict[str, Any]:
    """Build (or resume) a dataset at ``out``; returns :func:`describe` of the result.

    Either ``samples`` points from the sampler (default 1000; ``sampler`` is a spec, TOML
    path, or ``None`` for the problem's default) or the ``points`` JSON Lines file.
    ``pool`` runs the parts on an executor that is already up (from :func:`executor`,
    so several builds share the workers and their built solvers) instead of a new one.
    Raises :class:`DatasetError`, ``ProblemError`` or ``SolverError`` on bad input before
    any solve starts.
    """
    pb = get_problem(problem)
    horizons = sorted({int(n) for n in horizons})
    if not horizons or horizons[0] < 1:
        raise DatasetError("horizons must be integers >= 1")
    if part_size < 1:
        raise DatasetError(f"part size must be >= 1, got {part_size}")
    if not solvers or len(set(solvers)) != len(solvers):
        raise DatasetError(f"give each solver once, got {list(solvers)}")
    # values parsed as the solvers parse them ("1e-9" -> 1e-9): the API and the CLI write one spec
    options = {
        str(k): parse_option_value(v) if isinstance(v, str) else v for k, v in (solver_options or {}).items()
    }
    built = {name: cached_solver(pb.spec, name, options) for name in solvers}  # bad ones fail now
    if points is not None:
        if samples is not None:
            raise DatasetError("give either samples or points, not both")
        where = read_points(points, pb, horizons[-1])
        source = {"points": {"sha256": _sha256(Path(points)), "count": len(where.sample_id)}}
    else:
        samples = 1000 if samples is None else int(samples)
        if samples < 1:
            raise DatasetError(f"samples must be >= 1, got {samples}")
        smp = make_sampler(pb, sampler, n_ref=horizons[-1])
        ids = np.arange(samples, dtype=np.int64)
        where = Points(ids, *smp.sample(seed, ids))
        source = {"sampler": smp.spec, "seed": int(seed), "samples": samples}
        if smp.reference.get("family") == "file":  # the references are that file's content
            source["reference_file_sha256"] = _sha256(Path(smp.reference["path"]))
    spec = json.loads(
        json.dumps(
            {
                "problem": pb.spec,
                "solvers": [
                    {"name": n, "options": options, "resolved": getattr(s, "options", None)}
                    for n, s in built.items()
                ],
                "horizons": horizons,
                **source,
                "part_size": int(part_size),
            },
            default=str,
        )
    )
    out = Path(out)
    count = len(where.sample_id)
    bounds = {k: (lo, min(lo + part_size, count)) for k, lo in enumerate(range(0, count, part_size))}
    per_sample = len(horizons) * len(solvers)
    expected = {
        k: (int(where.sample_id[lo]), int(where.sample_id[hi - 1]), (hi - lo) * per_sample)
        for k, (lo, hi) in bounds.items()
    }
    manifest = _open_dataset(out, spec, len(bounds), None if points is None else str(points))
    with _exclusive(out):
        _reconcile(out, manifest, expected)
        todo = {
            k: {
                "problem": pb.spec,
                "solvers": [(n, options) for n in solvers],
                "horizons": horizons,
                **where.part(lo, hi),
            }
            for k, (lo, hi) in bounds.items()
            if part_name(k) not in manifest["parts"]
        }
        part_schema = schema(with_point_id=points is not None)
        total = sum(expected[k][2] for k in todo)
        with (
            nullcontext(pool) if pool is not None else executor(workers, scheduler) as ex,
            tqdm(total=total, unit="row", desc="build-dataset", disable=not progress or not todo) as bar,
        ):
            for k, rows in run_tasks(ex, solve_part, todo):
                table = pa.Table.from_pylist(rows, schema=part_schema)
                sink = pa.BufferOutputStream()
                pq.write_table(table, sink)
                data = sink.getvalue().to_pybytes()
                _write_atomic(out / part_name(k), data)
                manifest["parts"][part_name(k)] = _part_summary(
                    table, expected[k][:2], hashlib.sha256(data).hexdigest()
                )
                manifest["parts"] = dict(sorted(manifest["parts"].items()))
                _write_manifest(out, manifest)
                bar.update(len(rows))
    return describe(out)


# -- reading ---------------------------------------------------------------------------------------------
def check_dataset(path: str | Path) -> list[str]:
    """Re-hash every part: one message per missing or corrupt part (empty = intact)."""
    path = Path(path)
    manifest = read_manifest(path)
    problems = []
    for name, info in manifest["parts"].items():
        file = path / name
        if not file.exists():
            problems.append(f"{name}: missing")
        elif (digest := _sha256(file)) != info["sha256"]:
            problems.append(
                f"{name}: sha256 {digest[:12]}... does not match the manifest's {info['sha256'][:12]}..."
            )
    if not manifest["complete"]:
        problems.append(
            f"incomplete: {len(manifest['parts'])} of {manifest['n_parts']} parts; "
            "resume the build with the same command"
        )
    return problems


def _read_table(path: Path, manifest: dict[str, Any], columns: list[str] | None = None) -> pa.Table:
    problems = check_dataset(path)
    if problems:
        raise DatasetError(
            f"{path}: {problems[0]}" + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")
        )
    tables = [pq.read_table(path / name, columns=columns) for name in manifest["parts"]]
    return pa.concat_tables(tables)


def _content_hash(manifest: dict[str, Any]) -> str:
    digests = "".join(f"{name}:{p['sha256']}\n" for name, p in sorted(manifest["parts"].items()))
    return hashlib.sha256(digests.encode()).hexdigest()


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
        "content_hash": _content_hash(manifest),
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
        return _content_hash(self.manifest)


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
