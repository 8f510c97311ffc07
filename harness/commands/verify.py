"""``harness verify``: is a policy a faithful and safe approximation of N-step MPC, for every N?

Runs the checks of :mod:`harness.checks` against a dataset of exact solutions and closed loops
against exact MPC, writes ``report.json``/``report.md``/figures and exits 0 (all pass), 1 (a
check fails) or 2 (bad input, found before any work starts), so it can gate CI.
``harness verify --dataset PATH --bellman`` (no ``--policy``) checks the dataset itself.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from concurrent.futures import Executor
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import click
import numpy as np

from harness.cliutil import BadInput, parse_int_list, parse_key_values, problem_option, read_jsonl
from harness.parallel import InlineExecutor, executor
from harness.problems import Problem, ProblemError, get_problem
from harness.report import SCHEMA, format_table, header, write_report

#: the checks ``--checks all`` runs, in report order (``anytime`` runs only when asked for)
ALL_CHECKS = ("policy_error", "bellman", "closed_loop", "plant", "bounds")
KNOWN_CHECKS = (*ALL_CHECKS, "anytime")
#: checks that compare against the dataset's exact solutions
DATASET_CHECKS = {"policy_error", "bellman"}
#: checks that run the policy in closed loop at ``--cycles``
LOOP_CHECKS = {"closed_loop", "plant", "anytime"}
DEFAULTS: dict[str, Any] = {
    "solver": None,
    "problem": "vehicle",
    "horizons": None,
    "cycles": None,
    "samples": None,
    "initial_states": 50,
    "initial_states_file": None,
    "seed": 1,
    "reference": "sine:amplitude=1,period=5",
    "steps": 200,
    "plants": (),
    "mpc_solver": "ipopt",
    "mpc_options": {},
    "workers": None,
    "scheduler": None,
    "max_error": 0.02,
    "error_from": 5,
    "max_cost_gap": 0.05,
    "max_cost_ratio": 0.05,
    "cost_from": 7,
    "bound_tol": 1e-9,
    "budget_ms": None,
    "budget_profiles": None,
    "threads": 1,
    "progress": True,
    "echo": False,
}


class VerifyError(ValueError):
    """Bad input to :func:`run_verify` (unknown check, mismatched problems, bad files...)."""


def parse_checks(text: str | list[str]) -> list[str]:
    """``"all"`` or a comma list -> checks in report order."""
    items = text.split(",") if isinstance(text, str) else list(text)
    names = {s.strip() for s in items if s.strip()}
    if "all" in names:
        names = (names - {"all"}) | set(ALL_CHECKS)
    unknown = sorted(names - set(KNOWN_CHECKS))
    if unknown or not names:
        raise VerifyError(
            f"unknown check(s) {', '.join(unknown) or '(none)'}; known: {', '.join(KNOWN_CHECKS)}, all"
        )
    return [c for c in KNOWN_CHECKS if c in names]


def _int_list(value: Any, what: str) -> list[int] | None:
    if value is None or isinstance(value, list):
        return value
    try:
        return parse_int_list(str(value), what)
    except BadInput as err:
        raise VerifyError(err.message) from None


def read_initial_states(path: Path, problem: Problem) -> np.ndarray:
    """``{"x0": [...]}`` per line -> ``(K, n_x)``; any bad line is an error naming it."""
    rows = []
    try:
        lines = list(read_jsonl(path))
    except BadInput as err:
        raise VerifyError(err.message) from None
    for number, obj, error in lines:
        try:
            if error:
                raise ProblemError(error)
            if "x0" not in obj:
                raise ProblemError("needs key x0")
            rows.append(problem.check_point(obj["x0"], np.zeros((0, problem.n_r)), 0)[0])
        except (ProblemError, TypeError, ValueError) as err:
            raise VerifyError(f"{path}:{number}: {err}") from None
    if not rows:
        raise VerifyError(f"{path} holds no initial states")
    return np.stack(rows)


def _subset(data: Any, samples: int | None) -> Any:
    """The first ``samples`` samples of a dataset (all when ``None``)."""
    if samples is None:
        return data
    if samples < 1:
        raise VerifyError(f"--samples must be >= 1, got {samples}")
    cut = slice(0, samples)
    return dataclasses.replace(
        data,
        sample_id=data.sample_id[cut],
        x0=data.x0[cut],
        ref=data.ref[cut],
        u={n: v[cut] for n, v in data.u.items()},
        x={n: v[cut] for n, v in data.x.items()},
        cost={n: v[cut] for n, v in data.cost.items()},
        success={n: v[cut] for n, v in data.success.items()},
    )


@dataclasses.dataclass
class Plan:
    """Everything a verify run needs, validated before the first check starts."""

    policy: Any  # a BoundsMonitor around the loaded policy
    problem: Problem
    data: Any  # DatasetArrays or None
    checks: list[str]
    horizons: list[int]
    cycles: list[int]
    x0: np.ndarray
    reference: Any
    plants: list[str]
    opts: dict[str, Any]


def plan_verify(
    policy_spec: str, dataset: str | Path | None, checks: list[str] | str, **options: Any
) -> Plan:
    """Resolve and validate every input; raises :class:`VerifyError` (nothing has run yet)."""
    from harness.checks.bounds import BoundsMonitor
    from harness.dataset import DatasetError, load_dataset
    from harness.plants import PlantError, default_plants, parse_plant
    from harness.sampling import SamplerError, make_sampler, parse_reference
    from policies import PolicyError, load_policy
    from solvers import SolverError, get_solver

    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise TypeError(f"run_verify got unknown option(s) {', '.join(unknown)}")
    opts = {**DEFAULTS, **options}
    checks = parse_checks(checks)
    try:
        data = _subset(load_dataset(dataset, opts["solver"]), opts["samples"]) if dataset else None
        if data is None and set(checks) & DATASET_CHECKS:
            raise VerifyError(f"checks {', '.join(sorted(set(checks) & DATASET_CHECKS))} need --dataset PATH")
        problem = data.problem if data is not None else get_problem(opts["problem"])
        policy = load_policy(policy_spec, problem)
        if policy.problem.spec != problem.spec:
            raise VerifyError(
                f"policy {policy_spec!r} is for problem {policy.problem.spec} but "
                f"{'dataset ' + str(dataset) if data is not None else '--problem'} is for {problem.spec}"
            )
        horizons = _int_list(opts["horizons"], "--horizons") or (data.horizons if data is not None else [])
        if data is not None:
            missing = sorted(set(horizons) - set(data.horizons))
            if missing:
                raise VerifyError(f"dataset has no horizon(s) {missing}; it holds {data.horizons}")
        n_max = max(data.horizons) if data is not None else 15
        cycles = _int_list(opts["cycles"], "--cycles") or list(range(1, n_max + 1))
        asked = max([*horizons, *cycles] if set(checks) & LOOP_CHECKS else horizons or cycles)
        if asked > policy.max_cycles:
            raise VerifyError(
                f"policy {policy.name} answers for at most {policy.max_cycles} cycles, asked {asked}"
            )
        if min(opts["steps"], opts["initial_states"], opts["threads"]) < 1:
            raise VerifyError("--steps, --initial-states and --threads must be >= 1")
        if opts["initial_states_file"]:
            x0 = read_initial_states(Path(opts["initial_states_file"]), problem)
        else:
            x0, _ = make_sampler(problem, n_ref=1).sample(opts["seed"], range(opts["initial_states"]))
        reference, _ = parse_reference(opts["reference"])
        plants = list(opts["plants"]) or (default_plants(problem) if "plant" in checks else [])
        if "plant" in checks and not plants:
            raise VerifyError(f"no default mismatched plant for {problem.name!r}; give --plant SPEC")
        for spec in plants:
            parse_plant(spec, problem)
        if {"closed_loop", "plant"} & set(checks):
            get_solver(opts["mpc_solver"], problem, opts["mpc_options"])
        if "anytime" in checks:
            if opts["budget_ms"] is None or opts["budget_ms"] <= 0:
                raise VerifyError("--checks anytime needs --budget-ms > 0")
            if importlib.util.find_spec("harness.checks.anytime") is None:
                raise VerifyError("the anytime check is not available in this build")
            from harness.checks.anytime import DEFAULT_PROFILES, budget_profile
            from policies.anytime import recurrent_stepper

            for spec in opts["budget_profiles"] or DEFAULT_PROFILES:
                budget_profile(spec, opts["budget_ms"], opts["steps"])
            recurrent_stepper(policy, "torch")  # refuses a policy that is not recurrent
    except (DatasetError, PolicyError, PlantError, SamplerError, ProblemError, SolverError) as err:
        raise VerifyError(str(err)) from None
    monitor = BoundsMonitor(policy, opts["bound_tol"])
    return Plan(monitor, problem, data, checks, horizons, cycles, x0, reference, plants, opts)


def _run_check(name: str, plan: Plan, out: Path, pool: Executor) -> dict[str, Any]:
    from harness.checks.bellman_policy import check_bellman_policy
    from harness.checks.bounds import check_bounds
    from harness.checks.closed_loop import check_closed_loop, check_plants
    from harness.checks.policy_error import check_policy_error

    o, policy = plan.opts, plan.policy
    closed_loop = {
        "x0": plan.x0,
        "reference": plan.reference,
        "steps": o["steps"],
        "cycles": plan.cycles,
        "out_dir": out,
        "mpc_solver": o["mpc_solver"],
        "mpc_options": o["mpc_options"],
        "pool": pool,
        "max_cost_ratio": o["max_cost_ratio"],
        "from_cycles": o["cost_from"],
        "progress": o["progress"],
    }
    if name == "policy_error":
        return check_policy_error(policy, plan.data, plan.horizons, out, o["max_error"], o["error_from"])
    if name == "bellman":
        return check_bellman_policy(policy, plan.data, plan.horizons, out, o["max_cost_gap"], o["progress"])
    if name == "closed_loop":
        return check_closed_loop(policy, **closed_loop)
    if name == "plant":
        return check_plants(policy, plan.plants, **closed_loop)
    if name == "anytime":
        from harness.checks.anytime import check_anytime

        return check_anytime(
            policy, plan.problem, plan.x0, plan.reference, o["steps"], o["budget_ms"],
            o["budget_profiles"], out, o["progress"],
        )  # fmt: skip
    if "policy_error" not in plan.checks:  # bounds alone: look at the dataset's (or sampled) inputs
        if plan.data is not None:
            policy.controls(plan.data.x0, plan.data.ref[:, : max(plan.horizons or plan.cycles)])
        else:
            from harness.sampling import make_sampler

            x0, ref = make_sampler(plan.problem, n_ref=max(plan.cycles)).sample(
                o["seed"], range(len(plan.x0))
            )
            policy.controls(x0, ref)
    return check_bounds(policy)


def run_verify(
    policy_spec: str, dataset: str | Path | None, checks: list[str] | str, out: Path, **options: Any
) -> dict[str, Any]:
    """Run ``checks`` and write the report under ``out``; returns the report dict.

    ``options`` are the CLI's (``horizons``, ``cycles``, ``initial_states``, ``steps``, ``plants``,
    ``max_error``... see :data:`DEFAULTS`). Raises :class:`VerifyError` on bad input before any
    check runs; the report is rewritten after every check, so a later failure loses nothing.
    """
    plan = plan_verify(policy_spec, dataset, checks, **options)
    if (
        "torch" in sys.modules
    ):  # a torch policy: its small batches thrash with more threads next to MPC workers
        sys.modules["torch"].set_num_threads(plan.opts["threads"])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    o = plan.opts
    report: dict[str, Any] = {
        "schema": SCHEMA,
        "passed": False,
        "complete": False,
        "header": header(
            policy=policy_spec,
            dataset=str(dataset) if dataset else None,
            dataset_hash=plan.data.content_hash if plan.data is not None else None,
            dataset_solver=plan.data.solver if plan.data is not None else None,
            samples=int(plan.data.x0.shape[0]) if plan.data is not None else 0,
            problem=plan.problem.spec,
        ),
        "options": {
            "checks": plan.checks,
            "horizons": plan.horizons,
            "cycles": plan.cycles,
            "initial_states": int(plan.x0.shape[0]),
            "initial_states_file": o["initial_states_file"],
            "seed": o["seed"],
            "reference": o["reference"],
            "steps": o["steps"],
            "plants": plan.plants,
            "mpc_solver": o["mpc_solver"],
            "mpc_options": o["mpc_options"],
        },
        "thresholds": {
            "max_error": o["max_error"],
            "error_from_horizon": o["error_from"],
            "max_cost_gap": o["max_cost_gap"],
            "max_cost_ratio": o["max_cost_ratio"],
            "cost_from_cycles": o["cost_from"],
            "bound_tol": o["bound_tol"],
        },
        "checks": {},
    }
    needs_pool = {"closed_loop", "plant"} & set(plan.checks)
    with executor(o["workers"], o["scheduler"]) if needs_pool else nullcontext(InlineExecutor()) as pool:
        for name in plan.checks:
            section = _run_check(name, plan, out, pool)
            report["checks"][name] = section
            report["passed"] = all(s["passed"] for s in report["checks"].values())
            report["complete"] = len(report["checks"]) == len(plan.checks)
            write_report(report, out)
            if o["echo"]:
                click.echo(f"\n== {name}: {'PASS' if section['passed'] else 'FAIL'} ==")
                click.echo(format_table(section["summary"]))
    return report


@click.command()
@click.option(
    "--policy", "policy_spec", help="Policy spec: rmpc:PATH, mlp:PATH, solver:ipopt, closed-form, zero..."
)
@click.option(
    "--dataset", type=click.Path(path_type=Path), help="Dataset of exact solutions (harness build-dataset)."
)
@click.option("--solver", help="Which solver's rows of the dataset to compare with (default: its first).")
@problem_option("Used when no --dataset is given. ")
@click.option(
    "--checks",
    default="all",
    show_default=True,
    help=f"Comma list of {', '.join(KNOWN_CHECKS)}; 'all' = {', '.join(ALL_CHECKS)}.",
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
    default=50,
    show_default=True,
    help="Closed-loop initial states drawn from the problem's default sampler.",
)
@click.option(
    "--initial-states-file",
    type=click.Path(path_type=Path),
    help='JSON Lines of {"x0": [...]} instead of sampled initial states.',
)
@click.option("--seed", type=int, default=1, show_default=True, help="Seed for the sampled initial states.")
@click.option(
    "--reference",
    default="sine:amplitude=1,period=5",
    show_default=True,
    help="Closed-loop reference r(t); x_i tracks r(i dt).",
)
@click.option("--steps", type=int, default=200, show_default=True, help="Closed-loop steps.")
@click.option(
    "--plant",
    "plants",
    multiple=True,
    help="Mismatched plant (repeatable): vehicle:mass=1650,mu=0.8 or rk4:substeps=10.",
)
@click.option("--mpc-solver", default="ipopt", show_default=True, help="Exact MPC for the closed loop.")
@click.option("--mpc-option", "mpc_options", multiple=True, metavar="KEY=VALUE", help="MPC solver option.")
@click.option("--workers", type=int, help="Processes for closed-loop MPC (default: all cores).")
@click.option("--scheduler", help="dask.distributed scheduler address for closed-loop MPC.")
@click.option(
    "--threads",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="torch threads for policy inference (more threads thrash next to busy MPC workers).",
)
@click.option("--max-error", type=float, default=0.02, show_default=True, help="Largest allowed e_N.")
@click.option("--error-from", type=int, default=5, show_default=True, help="e_N is gated for N >= this.")
@click.option("--max-cost-gap", type=float, default=0.05, show_default=True, help="Largest mean V/V* - 1.")
@click.option(
    "--max-cost-ratio",
    type=float,
    default=0.05,
    show_default=True,
    help="Largest |L_policy/L_mpc - 1| in closed loop.",
)
@click.option("--cost-from", type=int, default=7, show_default=True, help="L is gated for c >= this.")
@click.option("--bound-tol", type=float, default=1e-9, show_default=True, help="Tolerance on [u_min, u_max].")
@click.option("--budget-ms", type=float, help="anytime: compute budget per control step [ms].")
@click.option(
    "--budget-profile",
    "budget_profiles",
    multiple=True,
    help="anytime: constant, random[:low=..,high=..,seed=..] or trace:FILE (repeatable).",
)
@click.option("--bellman", is_flag=True, help="Without --policy: the dataset's own Bellman check.")
@click.option("--tol", type=float, default=1e-6, show_default=True, help="--bellman: deviation threshold.")
@click.pass_context
def verify(ctx: click.Context, policy_spec, dataset, checks, out, bellman, tol, **options) -> None:
    """Verify a policy against exact MPC for every horizon: e_N, Bellman consistency,
    closed-loop cost L (nominal and mismatched plants) and control bounds.

    Writes OUT/report.json, OUT/report.md and figures, prints a PASS/FAIL table per check.
    Exit codes: 0 all checks pass, 1 a check fails, 2 bad input.

    Without --policy, `--dataset PATH --bellman [--samples K] [--tol T]` re-solves the tail
    problems along the dataset's own optimal trajectories.
    """
    quiet = bool((ctx.obj or {}).get("quiet"))
    if policy_spec is None:
        if not (bellman and dataset):
            raise BadInput("give --policy SPEC (or --dataset PATH --bellman to check a dataset)")
        from harness.checks.data_bellman import verify_dataset_bellman_cli

        sys.exit(
            verify_dataset_bellman_cli(
                str(dataset), options["samples"], tol, options["workers"], options["scheduler"], quiet
            )
        )
    options["plants"] = list(options["plants"])
    options["budget_profiles"] = list(options["budget_profiles"]) or None
    options["mpc_options"] = parse_key_values(options["mpc_options"], "--mpc-option")
    try:
        report = run_verify(policy_spec, dataset, checks, out, progress=not quiet, echo=True, **options)
    except VerifyError as err:
        raise BadInput(str(err)) from None
    click.echo(f"\nverify: {'PASS' if report['passed'] else 'FAIL'} (report: {out / 'report.md'})")
    sys.exit(0 if report["passed"] else 1)
