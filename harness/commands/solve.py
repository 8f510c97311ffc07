"""``harness solve``: exact N-step MPC solves for scripts (JSON) and people (a table)."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import click
import numpy as np

from harness.cliutil import BadInput, parse_floats, parse_key_values, problem_option
from harness.dataset.points import iter_point_lines
from harness.errors import HarnessError
from harness.io import strict_json
from harness.problems import Problem, ProblemError, get_problem
from harness.ranges import parse_int_list
from solvers import Solution, get_solver
from solvers.certificate import multistart


def problem_and_solver(problem: str, solver: str, options: tuple[str, ...]) -> tuple[Problem, Any]:
    """Resolve ``--problem``/``--solver``/``--solver-option`` (a bad one raises a ``HarnessError``)."""
    pb = get_problem(problem)
    return pb, get_solver(solver, pb, parse_key_values(options, "--solver-option"))


def solve_record(
    pb: Problem, solver: Any, x0: Any, ref: Any, horizon: int, starts: int = 0, seed: int = 0
) -> dict[str, Any]:
    """One solve as a JSON-able record, the certificate's verdict and residuals included; with
    ``starts`` the multistart probe's best cost, gap and flag (``multistart``) too."""
    with np.errstate(all="ignore"):  # a cost that overflows is reported as null, not warned about
        sol: Solution = solver.solve(x0, ref, horizon)
        record = {**sol.as_dict(), "problem": pb.name}
        if starts:
            x0_a, ref_a = pb.check_point(x0, ref, horizon)
            record["multistart"] = dataclasses.asdict(multistart(solver, sol, x0_a, ref_a, starts, seed))
    return json.loads(strict_json(record))


def _ok(record: dict[str, Any]) -> bool:
    """Certified optimal, and not beaten by the multistart probe when there was one."""
    return record["verdict"] == "optimal" and not record.get("multistart", {}).get("flagged", False)


def print_table(records: list[dict[str, Any]]) -> None:
    head = f"{'N':>3} {'u0':>12} {'cost':>12} {'verdict':<12} {'stationarity':>12} {'status':<34}"
    probe = any("multistart" in r for r in records)
    click.echo(f"{head} {'iter':>5} {'time [ms]':>10}" + (f" {'multistart gap':>14}" if probe else ""))
    for r in records:
        first = r["u"][: len(r["u"]) // r["horizon"]]  # u_0: every input (``u`` is flat, step-major)
        u0 = "-" if first[0] is None else ",".join(f"{v:.6f}" for v in first)
        cost = "-" if r["cost"] is None else f"{r['cost']:.6f}"
        stat = "-" if r.get("stationarity") is None else f"{r['stationarity']:.1e}"
        click.echo(
            f"{r['horizon']:>3} {u0:>12} {cost:>12} {r['verdict']:<12} {stat:>12} {r['status']:<34} "
            f"{r['iterations']:>5} {r['solve_time_s'] * 1e3:>10.3f}" + (_probe_cell(r) if probe else "")
        )


def _probe_cell(record: dict[str, Any]) -> str:
    m = record.get("multistart") or {}
    gap = m.get("gap")
    text = "-" if gap is None else f"{gap:.1e}" + (" NOT GLOBAL" if m.get("flagged") else "")
    return f" {text:>14}"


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
@click.option(
    "--multistart",
    type=click.IntRange(0, 1000),
    default=0,
    show_default=True,
    help="Global-optimality probe: re-solve from K random feasible starts and flag a solution "
    "more than 1e-6 (relative) above the best certified one found.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the multistart draws.")
def solve(problem, solver, solver_options, x0, ref, horizons, input_path, as_json, multistart, seed) -> None:
    """Solve N-step MPC problems exactly.

    One point: --x0 and --ref, with --horizon 1-15 for all horizons at once.
    Batch: --input FILE.jsonl writes JSON Lines (one per line and horizon, id echoed);
    bad lines are reported on stderr and skipped, the rest is still solved.

    Every solution gets the harness's own optimality certificate (primal infeasibility,
    stationarity, complementarity from the NLP's KKT conditions) and a verdict: optimal,
    uncertified (the solver said success, the residuals disagree), infeasible or solver_failed,
    next to the solver's own status.

    Exit codes: 0 every solution certified optimal (and, with --multistart, the best found),
    1 one was not, 2 bad input.
    """
    pb, slv = problem_and_solver(problem, solver, solver_options)
    if multistart and not (np.all(np.isfinite(pb.u_min)) and np.all(np.isfinite(pb.u_max))):
        raise BadInput(f"--multistart draws starts in the control box; {pb.name!r} has an unbounded control")
    wanted = parse_int_list(horizons) if horizons else None
    if input_path is not None:
        sys.exit(_solve_batch(pb, slv, input_path, wanted, multistart, seed))
    if x0 is None or ref is None:
        raise BadInput("give --x0 and --ref, or --input FILE.jsonl")
    x0_v, ref_v = parse_floats(x0, "--x0"), parse_floats(ref, "--ref")
    if not ref_v:
        raise BadInput("--ref needs at least one value")
    hs = wanted or [len(ref_v)]
    pb.check_input(x0_v, ref_v, max(hs))  # every horizon is checked before the first solve
    records = [solve_record(pb, slv, x0_v, ref_v, n, multistart, seed) for n in hs]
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


def _solve_batch(pb: Problem, slv: Any, path: Path, wanted: list[int] | None, starts: int, seed: int) -> int:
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
                record = solve_record(pb, slv, x0, ref, n, starts, seed)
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
