"""``harness build-dataset`` and ``harness dataset info|check``: exact optimal controls on disk."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from harness.cliutil import parse_key_values, problem_option
from harness.dataset import build_dataset, check_dataset, describe, format_summary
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
    type=click.IntRange(min=1),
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
    click.echo(json.dumps(summary) if as_json else format_summary(summary))
    sys.exit(1 if any(summary["failures"].values()) else 0)


@click.group("dataset")
def dataset() -> None:
    """Inspect built datasets."""


@dataset.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def info(path: Path, as_json: bool) -> None:
    """Rows, failures by status, retries and median solve time per horizon."""
    summary = describe(path)
    click.echo(json.dumps(summary) if as_json else format_summary(summary))


@dataset.command()
@click.argument("path", type=click.Path(path_type=Path))
def check(path: Path) -> None:
    """Re-hash every part against the manifest.

    Exit codes: 0 intact, 1 a part is missing or corrupt (or the build is incomplete),
    2 PATH is not a dataset.
    """
    problems = check_dataset(path)
    for line in problems:
        click.echo(f"FAIL {line}")
    click.echo("OK: every part matches its hash" if not problems else f"{len(problems)} problem(s) found")
    sys.exit(1 if problems else 0)
