"""``harness build-dataset`` and ``harness dataset info|check``: exact optimal controls on disk."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from harness.cliutil import MAX_PROCESSES, parse_key_values, problem_option
from harness.dataset import build_dataset, check_dataset, describe, format_summary
from harness.io import strict_json
from harness.ranges import parse_int_list


@click.command("build-dataset")
@problem_option()
@click.option(
    "--solver",
    "solvers",
    multiple=True,
    default=("ipopt",),
    show_default=True,
    help="Exact solver; repeat for several (--solver ipopt --solver bonmin), one row each.",
)
@click.option(
    "--solver-option",
    "solver_options",
    multiple=True,
    metavar="KEY=VALUE",
    help="Option for every solver, repeatable (tol=1e-10 goes to ipopt.tol).",
)
@click.option(
    "--horizons", "--horizon", "horizons", default="1-15", show_default=True, help="N: A-B range or list."
)
@click.option(
    "--samples", type=click.IntRange(min=1), help="Sampled points (default 1000; not with --points)."
)
@click.option("--seed", type=int, default=0, show_default=True, help="Sample i depends only on (seed, i).")
@click.option(
    "--sampler",
    type=click.Path(path_type=Path),
    help="Sampler spec (TOML, e.g. datasets/vehicle.toml); default: the problem's own box and sines.",
)
@click.option(
    "--points",
    type=click.Path(path_type=Path),
    help="JSON Lines with x0, ref and optional id: solve there instead of sampling.",
)
@click.option(
    "--part-size",
    type=click.IntRange(min=1),
    default=25,
    show_default=True,
    help="Samples per part file (the unit of work, of resuming and of parallelism).",
)
@click.option(
    "--workers",
    type=click.IntRange(1, MAX_PROCESSES),
    help="Local worker processes (default: all cores; 1 = in-process).",
)
@click.option("--scheduler", help="Dask scheduler address (tcp://host:8786): run the parts on that cluster.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Dataset directory.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.pass_context
def build_dataset_cmd(
    ctx,
    problem,
    solvers,
    solver_options,
    horizons,
    samples,
    seed,
    sampler,
    points,
    part_size,
    workers,
    scheduler,
    out,
    as_json,
) -> None:
    """Solve every sample for every horizon and store the full optimal sequences.

    Resumable: rerun the same command after a crash or kill and it continues where it
    stopped; a different spec on the same --out is refused. Failed solves are retried
    once from another initial guess and kept with their status.

    Exit codes: 0 built and every solve succeeded, 1 built with failed solves (kept and
    counted in the summary), 2 bad input.
    """
    summary = build_dataset(
        out,
        problem=problem,
        solvers=list(solvers),
        horizons=parse_int_list(horizons),
        samples=samples,
        seed=seed,
        sampler=sampler,
        points=points,
        solver_options=parse_key_values(solver_options, "--solver-option"),
        part_size=part_size,
        workers=workers,
        scheduler=scheduler,
        progress=not (ctx.obj or {}).get("quiet", False),
    )
    click.echo(strict_json(summary) if as_json else format_summary(summary))
    sys.exit(1 if any(summary["failures"].values()) else 0)


@click.group("dataset")
def dataset() -> None:
    """Inspect built datasets."""


NAMED = "Problem the dataset was built for, when it is loaded by import path (package.module:Class)."


@dataset.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--problem", help=NAMED)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as (strict) JSON.")
def info(path: Path, problem: str | None, as_json: bool) -> None:
    """Rows, failures by verdict (and status), retries and median solve time per horizon.

    Every part is re-hashed on the way: missing and damaged parts are named (the counts
    cover the intact ones). Exit codes: 0 summary printed (also for an incomplete or damaged
    dataset: the summary says so; `harness dataset check` exits 1 then), 2 PATH is not a
    dataset (no or a malformed dataset.json).
    """
    summary = describe(path, problem=problem)
    click.echo(strict_json(summary) if as_json else format_summary(summary))


@dataset.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--problem", help=NAMED)
def check(path: Path, problem: str | None) -> None:
    """Re-hash every part against the manifest and check its problem can be loaded.

    A problem given by import path is only loaded when you name it with --problem (a data
    file never chooses code to run); registered problems need nothing.

    Exit codes: 0 intact and usable, 1 a part is missing or corrupt, the build is incomplete,
    or the problem cannot be loaded (not registered here, or an import path not named with
    --problem), 2 PATH is not a dataset (no or a malformed dataset.json).
    """
    problems = check_dataset(path, problem=problem)
    for line in problems:
        click.echo(f"FAIL {line}")
    if problems:
        click.echo(f"{len(problems)} problem(s) found")
    else:
        click.echo("OK: every part matches its hash and the problem loads")
    sys.exit(1 if problems else 0)
