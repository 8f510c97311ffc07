"""``harness verify``: parses its options into :func:`harness.verification.verify` and prints.

Exit codes: 0 every gated check passes, 1 a check fails, checked nothing (its gate judged no row) or
no check was gated (each one reported, not gated: its gate is off), 2 bad input (found before any
work starts).
``harness verify --dataset PATH --bellman`` (no ``--policy``) checks the dataset itself.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from harness.checks import Section, Threshold, all_thresholds, registered
from harness.cliutil import MAX_PROCESSES, BadInput, parse_key_values, problem_option
from harness.report import VERDICTS, format_table
from harness.stats import Guarantee
from harness.verification import RESERVED, Settings
from harness.verification import verify as run_verify

DEFAULT = Settings()
#: this command's own parameters besides the settings: no threshold option may take their names
OWN = frozenset({"policy_spec", "bellman", "tol", "extra_thresholds", "no_mpc_cache"})
#: every registered check's thresholds but one that takes an option's name (verify refuses that check)
THRESHOLDS: list[Threshold] = [t for t in all_thresholds().values() if t.name not in RESERVED | OWN]


def with_thresholds(command):
    """Every registered check's thresholds as options, declared once in the check (with its range)."""
    for t in reversed(THRESHOLDS):
        text = f"{t.help} Range: {t.range_text}." if t.range_text else t.help
        command = click.option(
            t.flag, *t.aliases, t.name, type=t.type, default=t.default, show_default=True, help=text
        )(command)
    return command


def echo_section(name: str, section: Section) -> None:
    click.echo(f"\n== {name}: {VERDICTS[section.verdict]} ==")
    if section.vacuous is not None:
        click.echo(f"checked nothing: {section.vacuous}")
    if section.reported is not None:
        click.echo(f"reported, not gated (neither a pass nor a failure): {section.reported}")
    click.echo(format_table(section.summary))


@click.command()
@click.option(
    "--policy", "policy_spec", help="Policy spec: rmpc:PATH, mlp:PATH, solver:ipopt, closed-form, zero..."
)
@click.option(
    "--dataset", type=click.Path(path_type=Path), help="Dataset of exact solutions (harness build-dataset)."
)
@click.option("--solver", help="Which solver's rows of the dataset to compare with (default: its first).")
@problem_option("Used when no --dataset is given, or to name a dataset's import-path problem. ")
@click.option(
    "--checks",
    default="all",
    show_default=True,
    help=f"Comma list of {', '.join(registered())} or package.module:Class; 'all' = the built-in set.",
)
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=Path("reports/verify"),
    show_default=True,
    help="Report directory (report.json, report.md, PNG figures, trajectories).",
)
@click.option(
    "--horizons", "--horizon", "horizons", help="Horizons N for e_N and Bellman (default: the dataset's)."
)
@click.option("--samples", type=int, help="Use only the first K dataset samples (default: all).")
@click.option("--cycles", help="Closed-loop cycle counts c, e.g. 1-15 or 7,10,15 (default: 1..N_max).")
@click.option(
    "--initial-states",
    type=int,
    default=DEFAULT.initial_states,
    show_default=True,
    help="Closed-loop initial states drawn from the problem's default sampler.",
)
@click.option(
    "--initial-states-file",
    type=click.Path(path_type=Path),
    help='JSON Lines of {"x0": [...]} instead of sampled initial states.',
)
@click.option(
    "--seed", type=int, default=DEFAULT.seed, show_default=True, help="Seed for the sampled initial states."
)
@click.option(
    "--reference",
    default=DEFAULT.reference,
    help="Closed-loop reference r(t); x_i tracks r(i dt). Default: the problem's (harness problems).",
)
@click.option("--steps", type=int, default=DEFAULT.steps, show_default=True, help="Closed-loop steps.")
@click.option(
    "--plant",
    "plants",
    multiple=True,
    help="Mismatched plant (repeatable): vehicle:mass=1650,mu=0.8 or rk4:substeps=10.",
)
@click.option(
    "--mpc-solver",
    default=DEFAULT.mpc_solver,
    show_default=True,
    help="MPC for the closed loop: an exact solver, or acados-rti (one real-time iteration per step).",
)
@click.option("--mpc-option", "mpc_options", multiple=True, metavar="KEY=VALUE", help="MPC solver option.")
@click.option(
    "--mpc-cache",
    metavar="DIR",
    help="Keep exact-MPC closed loops here and reuse identical ones (default: $RMPC_HARNESS_CACHE, "
    "else the platform's user cache dir ($XDG_CACHE_HOME/rmpc-harness on Linux); `harness dataset "
    "cache` lists and clears it).",
)
@click.option(
    "--no-mpc-cache", is_flag=True, help="Solve every exact-MPC closed loop again and store none."
)
@click.option(
    "--workers",
    type=click.IntRange(1, MAX_PROCESSES),
    help="Processes for closed-loop MPC (default: all cores).",
)
@click.option("--scheduler", help="dask.distributed scheduler address for closed-loop MPC.")
@click.option(
    "--threads",
    type=click.IntRange(1, MAX_PROCESSES),
    default=DEFAULT.threads,
    show_default=True,
    help="torch threads for policy inference (more threads thrash next to busy MPC workers).",
)
@with_thresholds
@click.option(
    "--threshold",
    "extra_thresholds",
    multiple=True,
    metavar="NAME=VALUE",
    help="Any check's threshold by name (for checks given by import path).",
)
@click.option("--budget-ms", type=float, help="anytime: compute budget per control step [ms].")
@click.option(
    "--budget-profile",
    "budget_profiles",
    multiple=True,
    help="anytime: constant, random[:low=..,high=..,seed=..] or trace:FILE (repeatable).",
)
@click.option(
    "--guarantee",
    metavar="eps=E,mu=M,delta=D",
    help="Certificate: do the samples show P(error > E) <= M at confidence 1 - D? If not, how many would.",
)
@click.option("--bellman", is_flag=True, help="Without --policy: the dataset's own Bellman check.")
@click.option("--tol", type=float, default=1e-6, show_default=True, help="--bellman: deviation threshold.")
@click.pass_context
def verify(ctx: click.Context, policy_spec, dataset, checks, out, bellman, tol, extra_thresholds, **options):
    """Verify a policy against exact MPC for every horizon: e_N, Bellman consistency,
    closed-loop cost L (nominal and mismatched plants) and control bounds.

    Writes OUT/report.json, OUT/report.md and figures, prints a PASS/FAIL table per check.
    A check whose gate is off (falsify without --max-worst-error) is REPORTED, NOT GATED: neither
    a pass nor a failure (a non-finite policy output still fails it).
    Exit codes: 0 every gated check passes, 1 a check fails, CHECKED NOTHING (it passed, but its
    gate judged no row: e.g. every horizon below --error-from-horizon, every --cycles below
    --cost-from-cycles; lower the gate's start or add rows) or no check was gated (every one
    REPORTED, NOT GATED: turn a gate on), 2 bad input.

    Without --policy, `--dataset PATH --bellman [--samples K] [--tol T]` re-solves the tail
    problems along the dataset's own optimal trajectories.
    """
    quiet = bool((ctx.obj or {}).get("quiet"))
    if policy_spec is None:
        if not (bellman and dataset):
            raise BadInput("give --policy SPEC (or --dataset PATH --bellman to check a dataset)")
        from harness.checks.data_bellman import format_bellman_table, verify_dataset_bellman

        results = verify_dataset_bellman(
            dataset,
            options["samples"],
            tol,
            options["workers"],
            options["scheduler"],
            not quiet,
            options["problem"],
        )
        for result in results:
            click.echo(format_bellman_table(result))
        sys.exit(0 if all(r["passed"] for r in results) else 1)
    thresholds = {t.name: options.pop(t.name) for t in THRESHOLDS}
    thresholds.update(parse_key_values(extra_thresholds, "--threshold"))
    options["plants"] = tuple(options["plants"])
    options["budget_profiles"] = tuple(options["budget_profiles"]) or None
    options["mpc_options"] = parse_key_values(options["mpc_options"], "--mpc-option")
    if options.pop("no_mpc_cache"):
        if options["mpc_cache"]:
            raise BadInput("--mpc-cache and --no-mpc-cache contradict each other; give one")
        options["mpc_cache"] = False
    else:
        options["mpc_cache"] = options["mpc_cache"] or True
    if options["guarantee"] is not None:
        options["guarantee"] = Guarantee.parse(options["guarantee"])
    report = run_verify(
        policy_spec,
        dataset,
        checks,
        out,
        thresholds,
        on_section=echo_section,
        progress=not quiet,
        **options,
    )
    notes = [
        f"; {words}: {', '.join(names)}"
        for verdict, words in (("vacuous", "checked nothing"), ("reported", "reported, not gated"))
        if (names := [name for name, section in report.sections.items() if section.verdict == verdict])
    ]
    click.echo(f"\nverify: {VERDICTS[report.verdict]} (report: {out / 'report.md'}{''.join(notes)})")
    sys.exit(0 if report.passed else 1)
