"""Building (or resuming) a dataset: validate everything, then solve the missing parts in workers.

Bad input fails before the first solve. The points are cut into parts; the workers solve
them (:func:`harness.dataset.worker.solve_part`) and the client writes each part and then
the manifest, so a build killed at any moment resumes with the same command and ends with
exactly the rows of an uninterrupted build.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterable, Sequence
from concurrent.futures import Executor
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from harness.dataset import store
from harness.dataset.load import describe
from harness.dataset.points import Points, read_points
from harness.dataset.schema import DatasetError, schema
from harness.dataset.store import STARTS_KEY, part_name, part_summary, sha256_file, starts_text
from harness.dataset.worker import solve_part
from harness.io import write_atomic
from harness.parallel import cached_problem, cached_solver, executor, run_tasks
from harness.problems import Problem
from harness.progress import bar as progress_bar
from harness.sampling import make_sampler
from harness.solvers import Starts
from harness.solvers.options import parse_option_value
from harness.solvers.stored_options import check_stored_options

DEFAULT_PART_SIZE = 25
#: the longest horizon a build accepts (the sampler holds samples x N_max references in memory)
MAX_HORIZON = 10_000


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
    starts: Starts | tuple[str, int] | None = None,
) -> dict[str, Any]:
    """Build (or resume) a dataset at ``out``; returns :func:`describe` of the result.

    Either ``samples`` points from the sampler (default 1000; ``sampler`` is a spec, TOML
    path, or ``None`` for the problem's default) or the ``points`` JSON Lines file.
    ``pool`` runs the parts on an executor that is already up (from :func:`executor`,
    so several builds share the workers and their built solvers) instead of a new one.
    Each label is the best certified solution from the structured ``starts``
    (:class:`harness.solvers.Starts`, or ``(mode, random draws)`` as ``--starts`` and ``--random-starts``
    say; None: the problem's default), the draws seeded by ``seed``.
    Raises :class:`DatasetError`, ``ProblemError`` or ``SolverError`` on bad input before
    any solve starts.
    """
    pb = cached_problem(problem)
    horizons = _horizons(horizons)
    if part_size < 1:
        raise DatasetError(f"part size must be >= 1, got {part_size}")
    if not solvers or len(set(solvers)) != len(solvers):
        raise DatasetError(f"give each solver once, got {list(solvers)}")
    # values parsed as the solvers parse them ("1e-9" -> 1e-9): the API and the CLI write one spec
    options = {
        str(k): parse_option_value(v) if isinstance(v, str) else v for k, v in (solver_options or {}).items()
    }
    for name in solvers:  # the manifest stores them, and a manifest may only hold harmless ones
        check_stored_options(name, options, "a dataset stores its solver options in dataset.json: ")
    if starts is None:
        starts = Starts.default(pb)
    elif not isinstance(starts, Starts):
        starts = Starts.of_mode(pb, starts[0], starts[1], seed)
    if starts.random and not (np.all(np.isfinite(pb.u_min)) and np.all(np.isfinite(pb.u_max))):
        raise DatasetError(f"random starts draw in the control box; {pb.name!r} has an unbounded control")
    chosen = dataclasses.asdict(starts)
    built = {name: cached_solver(pb.spec, name, options, chosen) for name in solvers}  # bad ones fail now
    inexact = [name for name, s in built.items() if not getattr(s, "exact", True)]
    if inexact:
        raise DatasetError(
            f"{', '.join(inexact)}: a real-time solver (one iteration per call) gives no optima to store; "
            "build datasets with an exact solver (ipopt, fatrop, acados...)"
        )
    where, source = _points(pb, horizons[-1], samples, seed, sampler, points)
    solver_specs = [
        {"name": n, "options": options, "resolved": getattr(s, "options", None)} for n, s in built.items()
    ]
    spec = json.loads(
        json.dumps(
            {
                "problem": pb.spec,
                "solvers": solver_specs,
                "horizons": horizons,
                **source,
                "part_size": int(part_size),
                "starts": starts.spec(),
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
    # the executor first: a scheduler that cannot be used is refused before --out is created
    with nullcontext(pool) if pool is not None else executor(workers, scheduler) as ex:
        manifest = store.open_dataset(out, spec, len(bounds), None if points is None else str(points))
        with store.build_lock(out):
            store.reconcile(out, manifest, expected)
            todo = {
                k: {
                    "problem": pb.spec,
                    "solvers": [(n, options) for n in solvers],
                    "starts": chosen,
                    "horizons": horizons,
                    **where.part(lo, hi),
                }
                for k, (lo, hi) in bounds.items()
                if part_name(k) not in manifest["parts"]
            }
            part_schema = schema(with_point_id=points is not None)
            total = sum(expected[k][2] for k in todo)
            with progress_bar(
                total=total, unit="row", desc="build-dataset", progress=progress and bool(todo)
            ) as bar:
                for k, rows in run_tasks(ex, solve_part, todo):
                    table = pa.Table.from_pylist(rows, schema=part_schema)
                    _save_part(out, manifest, k, table, expected[k][:2])
                    bar.update(len(rows))
    return describe(out, problem=pb)


def _horizons(horizons: Iterable[int]) -> list[int]:
    """Sorted unique horizons, each in ``1..MAX_HORIZON`` (refused before anything is allocated)."""
    if isinstance(horizons, range):  # range(1, 10**9) is checked without expanding it
        if len(horizons) and (min(horizons) < 1 or max(horizons) > MAX_HORIZON):
            raise DatasetError(f"horizons must be integers in 1..{MAX_HORIZON}, got {horizons}")
    out: set[int] = set()
    for n in horizons:
        if isinstance(n, bool) or int(n) != n or not 1 <= int(n) <= MAX_HORIZON:
            raise DatasetError(f"horizons must be integers in 1..{MAX_HORIZON}, got {n!r}")
        out.add(int(n))
    if not out:
        raise DatasetError("give at least one horizon")
    return sorted(out)


#: the most samples a build takes (checked before the sample ids are allocated)
MAX_SAMPLES = 10_000_000


def _points(
    pb: Problem, n_max: int, samples: int | None, seed: int, sampler: Any, points: str | Path | None
) -> tuple[Points, dict[str, Any]]:
    """Where to solve, and the part of the spec that says so (a points file enters by its hash)."""
    if points is not None:
        if samples is not None:
            raise DatasetError("give either samples or points, not both")
        where = read_points(points, pb, n_max)
        return where, {"points": {"sha256": sha256_file(Path(points)), "count": len(where.sample_id)}}
    samples = 1000 if samples is None else int(samples)
    if not 1 <= samples <= MAX_SAMPLES:
        raise DatasetError(f"samples must be in 1..{MAX_SAMPLES}, got {samples}")
    smp = make_sampler(pb, sampler, n_ref=n_max)
    ids = np.arange(samples, dtype=np.int64)
    source: dict[str, Any] = {"sampler": smp.spec, "seed": int(seed), "samples": samples}
    if smp.reference.get("family") == "file":  # the references are that file's content
        source["reference_file_sha256"] = sha256_file(Path(smp.reference["path"]))
    return Points(ids, *smp.sample(seed, ids)), source


def _save_part(
    out: Path, manifest: dict[str, Any], k: int, table: pa.Table, samples: tuple[int, int]
) -> None:
    """Part k atomically, then the manifest that lists it (a kill between the two is reconciled)."""
    sink = pa.BufferOutputStream()
    # the part says how its rows were found: a manifest edited to claim other starts disagrees
    pq.write_table(table.replace_schema_metadata({STARTS_KEY: starts_text(manifest["spec"]["starts"])}), sink)
    data = sink.getvalue().to_pybytes()
    write_atomic(out / part_name(k), data)
    digest = hashlib.sha256(data).hexdigest()
    manifest["parts"][part_name(k)] = part_summary(table, samples, digest)
    manifest["parts"] = dict(sorted(manifest["parts"].items()))
    store.write_manifest(out, manifest)
