"""``harness build-dataset`` and ``harness dataset info|check``: exact optimal controls on disk."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from harness import mpc_cache
from harness.cliutil import MAX_PROCESSES, BadInput, parse_key_values, problem_option, starts_options
from harness.dataset import build_dataset, check_dataset, describe, format_summary
from harness.io import strict_json
from harness.ranges import parse_int_list
from harness.sampling import load_spec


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
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Sample i depends only on (seed, i); seeds the random starts.",
)
@starts_options
@click.option(
    "--sampler",
    type=click.Path(path_type=Path),
    help="Sampler spec: a TOML file, or a shipped one by name (vehicle, vehicle-lane-change, cstr, ...); "
    "default: the problem's own.",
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
    random_starts,
    start_mode,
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
    stopped; a different spec on the same --out is refused.

    Each label is the best certified (locally optimal) solution from structured starts: the
    previous horizon's optimum, the cold start, constant controls at the bounds, centre and
    quarter levels and single shooting from each (on a problem declared convex these are
    retries only, tried until one is certified), then --random-starts draws. A label that a
    neighbouring horizon's solution, cut or extended to its N, beats is re-solved from it;
    if that does not help, the row is flagged as a local optimum and left out of training
    and scoring. Rows record the starts tried, the winner and its gap over the first start.

    Exit codes: 0 built, every solve certified and no local optimum found, 1 built with failed
    solves or local optima (kept and counted in the summary), 2 bad input.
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
        starts=(start_mode, random_starts),
    )
    click.echo(strict_json(summary) if as_json else format_summary(summary))
    sys.exit(1 if any(summary["failures"].values()) or any(summary["local_optima"].values()) else 0)


@click.group("dataset")
def dataset() -> None:
    """Inspect built datasets and the exact-MPC closed-loop cache."""


NAMED = "Problem the dataset was built for, when it is loaded by import path (package.module:Class)."


@dataset.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--problem", help=NAMED)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as (strict) JSON.")
def info(path: Path, problem: str | None, as_json: bool) -> None:
    """Rows, failures by verdict (and status), retries and median solve time per horizon.

    Every part is re-hashed on the way: missing and damaged parts are named (the counts
    cover the intact ones). PATH may also be a closed-loop cache entry (`harness dataset
    cache list` prints their paths): its spec and, per c, states, failed solves and mean L.
    Exit codes: 0 summary printed (also for an incomplete or damaged dataset: the summary
    says so; `harness dataset check` exits 1 then), 2 PATH is not a dataset or a cache entry
    (no or a malformed dataset.json or closed-loops.json).
    """
    if mpc_cache.is_entry(path):
        summary = mpc_cache.describe_entry(path)
        click.echo(strict_json(summary) if as_json else mpc_cache.format_entry(summary))
        return
    summary = describe(path, problem=problem)
    click.echo(strict_json(summary) if as_json else format_summary(summary))


@dataset.command()
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--problem", help=NAMED)
def check(path: Path, problem: str | None) -> None:
    """Run the validation a load (verify, train) runs, and list everything it would refuse.

    Every part is re-hashed and its rows checked against the manifest (one row per sample,
    horizon and solver, the counts) and against the problem (dimensions, and each certified
    row's states, cost and bounds re-computed from its controls). A problem given by import
    path is only loaded when you name it with --problem (a data file never chooses code to
    run); registered problems need nothing. A closed-loop cache entry gets the check a verify
    does before using it: hashes, and every closed loop re-simulated through its plant.

    An intact dataset is then checked for local optima: for the same point, V_N <= J_N(the
    first N controls of the next horizon's solution) and V_M <= J_M(the previous horizon's
    solution extended by its last control); a certified row that violates either is listed.

    Exit codes: 0 intact, usable and no local optimum found, 1 a part is missing, corrupt or
    inconsistent, a local optimum was found, the build is incomplete, or the problem cannot be
    loaded (not registered here, or an import path not named with --problem), 2 PATH is not a
    dataset (no, a malformed or a self-contradicting dataset.json).
    """
    if mpc_cache.is_entry(path):
        problems = mpc_cache.check_entry(path, problem=problem)
    else:
        problems = check_dataset(path, problem=problem)
    for line in problems:
        click.echo(f"FAIL {line}")
    if problems:
        click.echo(f"{len(problems)} problem(s) found")
    else:
        click.echo("OK: every part is intact and agrees with the manifest and the problem")
    sys.exit(1 if problems else 0)


@dataset.command()
@click.option("--policy", "policy_spec", required=True, help="The policy to run (rmpc:PATH, mlp:PATH, ...).")
@click.option(
    "--problem", help="The policy's problem, for a spec that does not store one (zero, solver:...)."
)
@click.option("--sampler", help="Sampler of the initial states and references (default: the problem's own).")
@click.option(
    "--states", type=click.IntRange(1, 100_000), default=20, show_default=True, help="Closed loops."
)
@click.option(
    "--steps", type=click.IntRange(2, 100_000), default=40, show_default=True, help="Steps per loop."
)
@click.option("--horizon", type=click.IntRange(1), help="The horizon the policy answers at (default: N_max).")
@click.option(
    "--seed", type=click.IntRange(0), default=0, show_default=True, help="Seed of the initial states."
)
@click.option(
    "--out", type=click.Path(path_type=Path), required=True, help="Points file to write (JSON Lines)."
)
def visit(policy_spec: str, problem: str | None, sampler: str | None, states: int, steps: int,
          horizon: int | None, seed: int, out: Path) -> None:  # fmt: skip
    """Write the states a policy visits in closed loop as points to label (one DAgger round).

    \b
    harness dataset visit --policy rmpc:run.pt --out visits.jsonl
    harness build-dataset --problem cartpole --points visits.jsonl --horizons 1-20 --out visited
    harness train ... --imitation-dataset train --imitation-dataset visited

    Runs --states closed loops of --steps steps on the model from the sampler's initial states
    and references, and writes every visited state after the first with its reference window.
    """
    from harness.policies import load_policy

    from harness.errors import HarnessError
    from harness.experiments.visits import visited_points, write_points
    from harness.io import OutputError, writable_file

    try:
        writable_file(out, "points file --out")
    except OutputError as err:
        raise BadInput(str(err)) from None
    try:
        policy = load_policy(policy_spec, problem)
    except HarnessError:
        raise
    except Exception as err:  # noqa: BLE001 - a user's factory: its failure, in one line
        raise BadInput(
            f"cannot load policy {policy_spec!r}: {type(err).__name__}: {err}".splitlines()[0]
        ) from None
    n = horizon or min(policy.max_cycles, policy.problem.N_max)
    if n > policy.max_cycles:
        raise BadInput(f"--horizon {n}: {policy.name} answers for 1..{policy.max_cycles} cycles")
    spec = load_spec(sampler, policy.problem) if sampler else None
    try:
        points = visited_points(policy, spec, states, steps, n, seed)
    except HarnessError:
        raise
    except Exception as err:  # noqa: BLE001 - a policy's own code: its failure, in one line
        raise BadInput(f"policy {policy.name!r} raised {type(err).__name__}: {err}".splitlines()[0]) from None
    write_points(points, out)
    click.echo(f"{len(points)} visited states of {states} closed loops written to {out}")


CACHE_DIR = click.option(
    "--dir",
    "root",
    type=click.Path(path_type=Path),
    help="Cache root (default: $RMPC_HARNESS_CACHE, else the platform's user cache dir "
    "($XDG_CACHE_HOME/rmpc-harness on Linux), as verify's --mpc-cache).",
)


@dataset.group()
def cache() -> None:
    """The exact-MPC closed loops verify keeps and reuses (one entry per identical setting)."""


@cache.command("list")
@CACHE_DIR
@click.option("--json", "as_json", is_flag=True, help="Print the entries as JSON.")
def cache_list(root: Path | None, as_json: bool) -> None:
    """Every entry: key, problem, plant, solver, initial states, steps, cycle counts and size.

    `harness dataset info ENTRY` shows one in full, `harness dataset check ENTRY` validates it
    as verify would before using it. Anything else in the cache folder (a malformed entry, a
    link, a foreign file) is named on stderr, one line each, with why it is not used.
    """
    root = root or mpc_cache.default_root()
    good, bad = mpc_cache.scan(root)
    found = [mpc_cache.describe_entry(p) for p in good]
    if as_json:
        click.echo(strict_json(found))
    elif not found:
        click.echo(f"no closed loops cached under {mpc_cache.closed_loops_dir(root)}")
    else:
        for entry in found:
            spec, cycles = entry["spec"], [p["cycles"] for p in entry["cycles"]]
            click.echo(
                f"{entry['key'][:16]}  {spec['problem']['name']} plant={spec['plant']} {spec['solver']} "
                f"K={spec['initial_states']} steps={spec['steps']} c={','.join(map(str, cycles))} "
                f"{entry['bytes'] / 1e6:.2f} MB  {entry['path']}"
            )
    _report_skipped(bad, "not an entry")


@cache.command("clear")
@CACHE_DIR
@click.argument("keys", nargs=-1)
def cache_clear(root: Path | None, keys: tuple[str, ...]) -> None:
    """Delete every entry, or those whose key starts with one of KEYS; verify then solves again.

    Only folders laid out as the harness writes them are deleted; anything else in the cache
    folder (a link, a folder with files of yours, a malformed manifest) is left and named.
    """
    root = root or mpc_cache.default_root()
    gone, kept = mpc_cache.clear(root, list(keys) or None)
    click.echo(f"deleted {len(gone)} closed-loop cache entr{'y' if len(gone) == 1 else 'ies'}")
    _report_skipped(kept, "left")


def _report_skipped(skipped: list[tuple[Path, str]], what: str) -> None:
    """One line on stderr per folder a cache command did not use, and why (stdout stays the listing)."""
    for path, why in skipped:
        click.echo(f"{what}: {path}: {why}", err=True)
