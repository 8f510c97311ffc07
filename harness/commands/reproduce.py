"""``harness reproduce``: dataset, training (both objectives), verification, timing, one report."""

from __future__ import annotations

import time
from pathlib import Path

import click

from harness.cliutil import MAX_PROCESSES
from harness.experiments import profiles
from harness.experiments.pipeline import Run, StageFailed
from harness.experiments.reproduce import (
    PROFILES,
    check_readme,
    readme_results,
    report_only,
    stages,
    write_report,
)


@click.command()
@click.option(
    "--profile",
    type=click.Choice(profiles.choices()),
    default="quick",
    show_default=True,
    help=profiles.help_text({name: p.expected for name, p in PROFILES.items()}),
)
@click.option("--out", type=click.Path(path_type=Path), default=Path("reports/reproduce"), show_default=True)
@click.option(
    "--workers", type=click.IntRange(1, MAX_PROCESSES), help="Processes for solves (default: all cores)."
)
@click.option(
    "--readme",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Also rewrite this README's results section (claims table and figures).",
)
@click.option(
    "--reuse-committed",
    is_flag=True,
    help="Reuse finished stages recorded by another machine or checkout (a committed run.json) when "
    "their inputs, code and versions match; by default they are rerun here.",
)
@click.option(
    "--report-only",
    "report_only_",
    is_flag=True,
    help="Run nothing: rewrite OUT/report.md (and --readme's section) from OUT's files as they are "
    "(run.json, training logs, verify report, bench JSON).",
)
@click.pass_context
def reproduce(
    ctx: click.Context,
    profile: str,
    out: Path,
    workers: int | None,
    readme: Path | None,
    reuse_committed: bool,
    report_only_: bool,
) -> None:
    """Reproduce the paper end to end and write OUT/report.md, opening with the claims table.

    Each stage is a plain `harness` command recorded in OUT/run.json (command, seconds, exit
    code, versions, and a key over its inputs' content, the code and the versions). Rerunning
    the same command reuses a finished stage only when that key matches and it was made here,
    so an interrupted `paper` run continues where it stopped, and a stage whose dataset,
    checkpoint or sampler file changed runs again, as does everything after it.
    """
    p = PROFILES[profiles.resolve(profile)]
    if readme is not None:
        check_readme(readme)  # before the run: a README without the markers would fail at the end
    if report_only_:
        given = ctx.get_parameter_source("profile") is not click.core.ParameterSource.DEFAULT
        report = report_only(out, profile if given else None)  # a RunError: one line, exit 2
        if readme is not None:
            readme_results(report, readme)
        click.echo(f"report: {report} (from the files of {out}; nothing was run)")
        return
    run = Run(
        out, {"profile": p.name, "workers": workers}, reuse_committed=reuse_committed
    )  # checks OUT and its run.json first
    click.echo(f"harness reproduce --profile {p.name}: expect {p.expected}; results in {out}/report.md")
    start = time.monotonic()
    try:
        for stage in stages(p, out, workers):
            run.run(stage, echo=click.echo)
    except StageFailed as err:
        raise click.ClickException(
            f"{err} (finished stages are kept in {run.path}; rerun to continue)"
        ) from None
    report = write_report(p, out, run.record, run.outcome)
    if readme is not None:
        readme_results(report, readme)
    run.record["total_seconds"] = round(time.monotonic() - start, 1)
    run.save()
    click.echo(f"report: {report} ({run.record['total_seconds']:.0f} s)")
