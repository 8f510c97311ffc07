"""``harness solve``: exact N-step MPC solves for scripts (JSON) and people (a table)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click
import numpy as np
from harness.solvers import Solution, Starts, get_solver

from harness.cliutil import BadInput, parse_floats, parse_key_values, problem_option, starts_options
from harness.dataset.points import iter_point_lines
from harness.errors import HarnessError
from harness.io import strict_json
from harness.problems import Problem, ProblemError, get_problem
from harness.ranges import parse_int_list


def problem_and_solver(
    problem: str, solver: str, options: tuple[str, ...], starts: Starts | None | str = "default"
) -> tuple[Problem, Any]:
    """Resolve ``--problem``/``--solver``/``--solver-option`` (a bad one raises a ``HarnessError``)."""
    pb = get_problem(problem)
    return pb, get_solver(solver, pb, parse_key_values(options, "--solver-option"), starts)


def solve_record(pb: Problem, solver: Any, x0: Any, ref: Any, horizon: int) -> dict[str, Any]:
    """One solve as a JSON-able record: the certificate's verdict and residuals, and how the
    starts found it (``starts``, ``start``, ``start_gap``) when there were several."""
    with np.errstate(all="ignore"):  # a cost that overflows is reported as null, not warned about
        sol: Solution = solver.solve(x0, ref, horizon)
        record = {**sol.as_dict(), "problem": pb.name}
    return json.loads(strict_json(record))


def _ok(record: dict[str, Any]) -> bool:
    return record["verdict"] == "optimal"


def print_table(records: list[dict[str, Any]]) -> None:
    head = f"{'N':>3} {'u0':>12} {'cost':>12} {'verdict':<12} {'stationarity':>12} {'status':<34}"
    searched = any("starts" in r for r in records)
    click.echo(
        f"{head} {'iter':>5} {'time [ms]':>10}"
        + (f" {'starts':>6} {'best start':<16} {'gap':>8}" if searched else "")
    )
    for r in records:
        first = r["u"][: len(r["u"]) // r["horizon"]]  # u_0: every input (``u`` is flat, step-major)
        u0 = "-" if first[0] is None else ",".join(f"{v:.6f}" for v in first)
        cost = "-" if r["cost"] is None else f"{r['cost']:.6f}"
        stat = "-" if r.get("stationarity") is None else f"{r['stationarity']:.1e}"
        click.echo(
            f"{r['horizon']:>3} {u0:>12} {cost:>12} {r['verdict']:<12} {stat:>12} {r['status']:<34} "
            f"{r['iterations']:>5} {r['solve_time_s'] * 1e3:>10.3f}" + (_search_cells(r) if searched else "")
        )
    click.echo(
        "optimal = certified locally optimal (KKT residuals within tolerance)"
        + (
            "; the best of the starts tried (iter and time summed over them), gap = how much it beat "
            "the first start"
            if searched
            else ""
        )
    )


def _search_cells(record: dict[str, Any]) -> str:
    gap = record.get("start_gap")
    text = "-" if gap is None else f"{gap:.1e}"
    return f" {record.get('starts', 1):>6} {record.get('start', '-'):<16} {text:>8}"


@click.command()
@problem_option()
@click.option(
    "--solver",
    default="ipopt",
    show_default=True,
    help="ipopt, bonmin, fatrop, sqpmethod, acados or acados-rti (or a registered one).",
)
@click.option(
    "--solver-option",
    "solver_options",
    multiple=True,
    metavar="KEY=VALUE",
    help="Solver option, repeatable (tol=1e-10 goes to ipopt.tol).",
)
@click.option("--x0", help="Initial state, comma-separated (vehicle: y,phi,v_y,omega).")
@click.option("--ref", help="References r_1..r_N, comma-separated; r_i is the reference for x_i.")
@click.option(
    "--horizon", "--horizons", "horizons", help="N, a range A-B or a list (default: number of --ref values)."
)
@click.option(
    "--input",
    "input_path",
    type=click.Path(path_type=Path),
    help="Batch mode: JSON Lines with x0, ref, optional horizon and id.",
)
@click.option("--json", "as_json", is_flag=True, help="Print a JSON array instead of a table.")
@starts_options
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the random starts.")
def solve(
    problem, solver, solver_options, x0, ref, horizons, input_path, as_json, start_mode, random_starts, seed
) -> None:
    """Solve N-step MPC problems exactly.

    One point: --x0 and --ref, with --horizon 1-15 for all horizons at once.
    Batch: --input FILE.jsonl writes JSON Lines (one per line and horizon, id echoed);
    bad lines are reported on stderr and skipped, the rest is still solved.

    Every solution gets the harness's own optimality certificate (primal infeasibility,
    stationarity, complementarity from the NLP's KKT conditions) and a verdict: optimal
    (certified LOCALLY optimal), uncertified (the solver said success, the residuals disagree),
    infeasible or solver_failed, next to the solver's own status. On a nonconvex problem a
    certified optimum can be a worse local one, so every structured start is solved and the
    best certified solution is returned, with how many starts were tried, which one won and
    by how much it beat the first (`starts`, `start`, `start_gap`).

    Exit codes: 0 every solution certified optimal, 1 one was not, 2 bad input.
    """
    pb = get_problem(problem)
    if random_starts and not (np.all(np.isfinite(pb.u_min)) and np.all(np.isfinite(pb.u_max))):
        raise BadInput(f"--random-starts draws in the control box; {pb.name!r} has an unbounded control")
    starts = Starts.of_mode(pb, start_mode, random_starts, seed)
    pb, slv = problem_and_solver(problem, solver, solver_options, starts)
    wanted = parse_int_list(horizons) if horizons else None
    if input_path is not None:
        sys.exit(_solve_batch(pb, slv, input_path, wanted))
    if x0 is None or ref is None:
        raise BadInput("give --x0 and --ref, or --input FILE.jsonl")
    x0_v, ref_v = parse_floats(x0, "--x0"), parse_floats(ref, "--ref")
    if not ref_v:
        raise BadInput("--ref needs at least one value")
    hs = wanted or [len(ref_v)]
    pb.check_input(x0_v, ref_v, max(hs))  # every horizon is checked before the first solve
    records = [solve_record(pb, slv, x0_v, ref_v, n) for n in hs]
    if as_json:
        click.echo(strict_json(records))
    else:
        print_table(records)
    sys.exit(0 if all(_ok(r) for r in records) else 1)


def _line_horizons(obj: dict[str, Any], ref: np.ndarray, wanted: list[int] | None) -> list[int]:
    line_h = obj.get("horizon")
    if line_h is None:
        return wanted or [len(ref)]
    if isinstance(line_h, bool) or not isinstance(line_h, (int, str)):
        raise ProblemError(f"horizon must be an integer, a range A-B or a comma list, got {line_h!r}")
    return parse_int_list(str(line_h))


def _solve_batch(pb: Problem, slv: Any, path: Path, wanted: list[int] | None) -> int:
    """Solve every good line; each bad one is an ``Error: FILE:LINE: ...`` on stderr. Exit code."""
    bad = failed = 0
    # the shared reader: a line that is not JSON (or nested too deeply for the parser), not an
    # object or without a usable x0 and ref is an error of its own; an unreadable file is one error
    for number, point, error in iter_point_lines(path, pb, 0):
        try:
            if error:
                raise ProblemError(error)
            obj, x0, ref = point.fields, point.x0, point.ref
            hs = _line_horizons(obj, ref, wanted)
            if not hs or hs[0] < 1:
                raise ProblemError("ref needs at least one value")
            pb.check_input(x0, ref, hs[-1])  # all of the line's horizons, before its first solve
            records = []
            for n in hs:
                record = solve_record(pb, slv, x0, ref, n)
                records.append({"id": obj["id"], **record} if "id" in obj else record)
        except (HarnessError, BadInput, TypeError, ValueError) as err:
            bad += 1
            message = err.message if isinstance(err, BadInput) else str(err).partition("\n")[0]
            click.echo(f"Error: {path}:{number}: {message}", err=True)
            continue
        for record in records:
            failed += not _ok(record)
            click.echo(strict_json(record))
    return 2 if bad else (1 if failed else 0)
