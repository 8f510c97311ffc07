"""``harness suite``: the benchmark across the problem suite, and its leaderboard."""

from __future__ import annotations

import time
from contextlib import nullcontext
from pathlib import Path

import click

from harness.cliutil import MAX_PROCESSES, BadInput
from harness.experiments import profiles
from harness.experiments.leaderboard import check_readme, readme_summary, write_leaderboard
from harness.experiments.pipeline import Run
from harness.experiments.publish import publish
from harness.experiments.suite import POLICIES, PROFILES, commands, dask_call, execute, plan


def _names(text: str | None, known: tuple[str, ...] | None, what: str) -> tuple[str, ...] | None:
    """``"a,b"`` -> ``("a", "b")``; with ``known``, every name must be one of them."""
    if text is None:
        return None
    names = tuple(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    if not names:
        raise BadInput(f"--{what} needs at least one name")
    unknown = [n for n in names if known is not None and n not in known]
    if unknown:
        raise BadInput(f"unknown {what} {', '.join(unknown)}; choose from {', '.join(known)}")
    return names


@click.group()
def suite() -> None:
    """Every problem of the suite x every learned policy against exact MPC: one leaderboard."""


@suite.command("run")
@click.option(
    "--profile",
    type=click.Choice(profiles.choices(aliases=False)),
    default="quick",
    show_default=True,
    help=profiles.help_text({name: p.expected for name, p in PROFILES.items()}, aliases=False),
)
@click.option(
    "--problems",
    help="Comma list of problem specs (default: the profile's), e.g. vehicle,chain:masses=5.",
)
@click.option("--policies", help=f"Comma list of learned policies (default: all): {', '.join(POLICIES)}.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("reports/suite"), show_default=True)
@click.option(
    "--workers", type=click.IntRange(1, MAX_PROCESSES), help="Processes for solves (default: all cores)."
)
@click.option(
    "--scheduler",
    help="dask.distributed scheduler address: datasets and verifies send their solves there and "
    "training runs are cluster tasks (the workers must share this file system); timing stays here.",
)
@click.option(
    "--reuse-committed",
    is_flag=True,
    help="Reuse finished stages recorded by another machine or checkout when their inputs, code and "
    "versions match (by default they are rerun here).",
)
@click.option(
    "--readme",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Also rewrite this README's suite section from the leaderboard.",
)
@click.option("--dry-run", is_flag=True, help="Print the stages' commands and run nothing.")
def run_cmd(
    profile: str,
    problems: str | None,
    policies: str | None,
    out: Path,
    workers: int | None,
    scheduler: str | None,
    reuse_committed: bool,
    readme: Path | None,
    dry_run: bool,
) -> None:
    """Build, train, verify and time every policy on every problem; write OUT/leaderboard.md.

    Each stage is a plain `harness` command recorded in OUT/run.json with its budget, seconds,
    exit code and a key over its inputs, the code and the versions; a rerun reuses finished
    stages whose key matches, so an interrupted run continues, and `--problems` runs a profile in
    parts. A failed stage (a crash or bad input) stops only the stages that need it; the
    leaderboard shows it failing and the command exits 1. A policy that fails a verify gate is a
    result, not a failed stage: the leaderboard shows it failing and the command exits 0.
    """
    p = PROFILES[profile]
    the_plan = plan(
        p,
        out,
        _names(problems, None, "problems"),
        _names(policies, tuple(POLICIES), "policies"),
        workers,
        scheduler,
    )
    if dry_run:
        click.echo("\n".join(commands(the_plan)))
        return
    if readme is not None:
        check_readme(readme)
    # the scheduler first: an address that cannot be used is refused before OUT is touched
    with dask_call(scheduler) if scheduler is not None else nullcontext() as remote:
        run = Run(
            out,
            {"profile": p.name, "workers": workers},
            reuse_committed=reuse_committed,
            carry=("problems", "policies", "planned", "failed"),
        )
        click.echo(
            f"harness suite run --profile {p.name}: expect {p.expected}; results in {out}/leaderboard.md"
        )
        start = time.monotonic()
        failed = execute(run, the_plan, echo=click.echo, remote=remote)
    board = write_leaderboard(out)
    if readme is not None:
        readme_summary(board, readme)
    run.record["total_seconds"] = round(time.monotonic() - start, 1)
    run.save()
    click.echo(f"leaderboard: {board} ({run.record['total_seconds']:.0f} s)")
    if failed:
        raise click.exceptions.Exit(1)


@suite.command("report")
@click.option("--out", type=click.Path(path_type=Path), default=Path("reports/suite"), show_default=True)
@click.option(
    "--readme",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Also rewrite this README's suite section.",
)
def report_cmd(out: Path, readme: Path | None) -> None:
    """Rewrite OUT/leaderboard.md, .json and the figures from a run's files alone (runs nothing)."""
    if readme is not None:
        check_readme(readme)  # before anything is written: a README that cannot take the block says so
    board = write_leaderboard(out)
    if readme is not None:
        readme_summary(board, readme)
    click.echo(f"leaderboard: {board} (from the files of {out}; nothing was run)")


@suite.command("publish")
@click.option("--out", type=click.Path(path_type=Path), default=Path("reports/suite"), show_default=True)
@click.option(
    "--dest",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("policies/pretrained"),
    show_default=True,
    help="Where the checkpoints go (as rmpc:pretrained/PROBLEM once shipped in the package).",
)
def publish_cmd(out: Path, dest: Path) -> None:
    """Ship each problem's balanced RMPC run of a suite run as DEST/PROBLEM-rmpc.pt, with its training
    log and command (DEST/suite-policies.json); the vehicle keeps its own longer-trained policy."""
    for path in publish(out, dest):
        click.echo(f"shipped {path}")
