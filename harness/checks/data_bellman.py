"""Bellman check of a dataset: is every stored sequence optimal along its own trajectory?

By the principle of optimality the tail of an N-step optimum from ``x_i`` is the
(N-i)-step optimum there with references ``r_{i+1..N}``: ``u^N_i = u^{N-i}_0`` and
``V^N - sum_{j<=i} l_j = V^{N-i}``. Re-solving those tails exposes local minima, loose
tolerances and failed solves in the data before anything is trained or scored on it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from harness.checks.base import VerifyError
from harness.dataset import DatasetArrays, load_dataset, read_manifest
from harness.parallel import cached_solver, executor, run_tasks
from harness.problems import get_problem
from harness.progress import bar
from harness.solvers import SolverError
from harness.solvers.starts import horizon_inconsistencies
from harness.solvers.stored_options import check_stored_options

#: samples per task sent to a worker
CHUNK = 8


def check_tails(task: dict[str, Any]) -> list[dict[str, Any]]:
    """Re-solve the tails of each stored sequence (runs in a worker); one record per tail."""
    pb = get_problem(task["problem"])
    solver = cached_solver(task["problem"], task["solver"], task["options"])
    out = []
    for item in task["items"]:
        x0, u, x, ref, n = item["x0"], item["u"], item["x"], item["ref"], item["horizon"]
        to_go = item["cost"] - np.cumsum(pb.stage_costs(x0, u, ref))
        for i in range(1, n):
            record = {"sample_id": item["sample_id"], "horizon": n, "i": i}
            try:
                tail = solver.solve(x[i], ref[i:], n - i)
            except SolverError as err:
                out.append(
                    {**record, "u_dev": math.nan, "v_dev": math.nan, "status": str(err), "success": False}
                )
                continue
            out.append(
                {
                    **record,
                    "u_dev": float(np.max(np.abs(u[i] - tail.u[0]))),
                    "v_dev": float(abs(to_go[i - 1] - tail.cost)),
                    "status": tail.status,
                    "success": bool(tail.certified),
                }
            )
    return out


def _devs(record: dict[str, Any]) -> dict[str, float | None]:
    """The deviations, None where the tail solve raised (JSON has no NaN)."""
    return {k: record[k] if math.isfinite(record[k]) else None for k in ("u_dev", "v_dev")}


def _largest(values: list[float]) -> float | None:
    return max(values) if values else None


def check_dataset_bellman(
    data: DatasetArrays,
    samples: int | None,
    tol: float,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
) -> dict:
    """Per horizon the largest tail deviations over the first ``samples`` samples (all if None).

    A tail is flagged when a deviation exceeds ``tol`` or its solve fails; a stored row
    whose own solve failed is flagged once (``i = 0``, status ``failed in dataset``), and so
    is a certified row that is a local optimum: flagged so by its build, or beaten by a
    neighbouring horizon's solution (:func:`harness.solvers.starts.horizon_inconsistencies`; these
    are counted as ``local_optima`` per horizon). ``passed`` means nothing was flagged.
    """
    take = len(data.sample_id) if samples is None else min(int(samples), len(data.sample_id))
    spec = data.manifest["spec"]
    options = next(s["options"] for s in spec["solvers"] if s["name"] == data.solver)
    check_stored_options(data.solver, options)  # the tails are solved with them: a file's data
    flagged: list[dict[str, Any]] = []
    items = []
    for n in data.horizons:
        for k in range(take):
            sid = int(data.sample_id[k])
            if not data.success[n][k]:
                local = n in data.local_optimum and data.local_optimum[n][k]
                flagged.append(
                    {
                        "sample_id": sid,
                        "horizon": n,
                        "i": 0,
                        "u_dev": None,
                        "v_dev": None,
                        "status": "local optimum in dataset" if local else "failed in dataset",
                    }
                )
            elif n > 1:
                items.append(
                    {
                        "sample_id": sid,
                        "horizon": n,
                        "x0": data.x0[k],
                        "u": data.u[n][k],
                        "x": data.x[n][k],
                        "ref": data.ref[k, :n],
                        "cost": float(data.cost[n][k]),
                    }
                )
    chunk = max(1, CHUNK * len(data.horizons))
    tasks = {
        j: {
            "problem": data.problem.spec,
            "solver": data.solver,
            "options": options,
            "items": items[lo : lo + chunk],
        }
        for j, lo in enumerate(range(0, len(items), chunk))
    }
    records: list[dict[str, Any]] = []
    total = sum(item["horizon"] - 1 for item in items)
    with (
        executor(workers, scheduler) as ex,
        bar(total=total, unit="tail", desc="bellman", progress=progress) as shown,
    ):
        for _, part in run_tasks(ex, check_tails, tasks):
            records += part
            shown.update(len(part))
    # a label a neighbouring horizon's solution beats is a local optimum, whatever its tails say
    sub = {n: data.u[n][:take] for n in data.horizons}
    costs = {n: data.cost[n][:take] for n in data.horizons}
    for inc in horizon_inconsistencies(data.problem, data.x0[:take], data.ref[:take], sub, costs):
        flagged.append(
            {
                "sample_id": int(data.sample_id[inc.index]),
                "horizon": inc.horizon,
                "i": 0,
                "u_dev": None,
                "v_dev": float(inc.cost - inc.bound),
                "status": f"local optimum: the N={inc.source} solution costs {inc.gap:.1e} less",
            }
        )
    horizons = []
    for n in data.horizons:
        mine = [r for r in records if r["horizon"] == n]
        bad = [r for r in mine if not r["success"] or not (r["u_dev"] <= tol and r["v_dev"] <= tol)]
        flagged += [{**{k: r[k] for k in ("sample_id", "horizon", "i", "status")}, **_devs(r)} for r in bad]
        failed_rows = sum(1 for f in flagged if f["horizon"] == n and f["i"] == 0)
        horizons.append(
            {
                "N": n,
                "max_u_dev": _largest([r["u_dev"] for r in mine if math.isfinite(r["u_dev"])]),
                "max_v_dev": _largest([r["v_dev"] for r in mine if math.isfinite(r["v_dev"])]),
                "flagged": len(bad) + failed_rows,
                "local_optima": sum(
                    1 for f in flagged if f["horizon"] == n and f["status"].startswith("local optimum")
                ),
                "checked": len(mine),
            }
        )
    flagged.sort(key=lambda f: (f["horizon"], f["sample_id"], f["i"]))
    return {
        "passed": not flagged,
        "tol": tol,
        "solver": data.solver,
        "samples": take,
        "horizons": horizons,
        "flagged_rows": flagged,
    }


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.2e}"


def format_bellman_table(result: dict) -> str:
    """The per-horizon PASS/FAIL table and the first flagged rows, as text."""
    lines = [
        f"Bellman check of the data ({result['solver']}, {result['samples']} samples, tol {result['tol']:g})",
        f"{'N':>3} {'checked':>8} {'max|du|':>10} {'max|dV|':>10} {'flagged':>8}  result",
    ]
    for h in result["horizons"]:
        lines.append(
            f"{h['N']:>3} {h['checked']:>8} {_fmt(h['max_u_dev']):>10} {_fmt(h['max_v_dev']):>10} "
            f"{h['flagged']:>8}  {'FAIL' if h['flagged'] else 'PASS'}"
        )
    for f in result["flagged_rows"][:10]:
        lines.append(
            f"  flagged: sample {f['sample_id']} N={f['horizon']} i={f['i']} "
            f"du={_fmt(f['u_dev'])} dV={_fmt(f['v_dev'])} {f['status']}"
        )
    if len(result["flagged_rows"]) > 10:
        lines.append(f"  ... and {len(result['flagged_rows']) - 10} more flagged")
    lines.append("PASS" if result["passed"] else f"FAIL: {len(result['flagged_rows'])} flagged")
    return "\n".join(lines)


def verify_dataset_bellman(
    path: str | Path,
    samples: int | None,
    tol: float,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    problem: Any = None,
) -> list[dict]:
    """The Bellman check of every solver's rows of the dataset at ``path`` (``problem`` names an
    import-path problem the manifest refers to, see :func:`harness.problems.problem_from_stored`)."""
    if samples is not None and samples < 1:
        raise VerifyError(f"--samples must be >= 1, got {samples}")
    if not tol > 0:
        raise VerifyError(f"--tol must be > 0, got {tol}")
    solvers = [s["name"] for s in read_manifest(path)["spec"]["solvers"]]
    return [
        check_dataset_bellman(
            load_dataset(path, name, problem=problem), samples, tol, workers, scheduler, progress
        )
        for name in solvers
    ]
