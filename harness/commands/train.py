"""``harness train``: the paper's Algorithm 1 (or the balanced variant, or the mlp and stepmlp baselines)."""

from __future__ import annotations

import hashlib
import math
import os
import shlex
from pathlib import Path
from typing import Any

import click
from harness.policies.base import PolicyError
from harness.policies.recipes import load_recipe, shipped
from harness.policies.rmpc import parse_arch
from harness.policies.runs import run_paths, train_runs
from harness.policies.training import (
    CONSTRAINT_METHODS,
    CONSTRAINT_PENALTY,
    GRAD_CLIP,
    IMITATION_LOSSES,
    KINDS,
    OBJECTIVES,
    SCHEDULES,
    Trainer,
    TrainSettings,
)

from harness.cliutil import MAX_PROCESSES, NONNEGATIVE, BadInput, problem_option, threads_option
from harness.problems import get_problem
from harness.ranges import parse_int_list
from harness.sampling import load_spec

#: options a resumed run takes from its checkpoint; giving a different value is an error
FIXED_ON_RESUME = (
    "problem",
    "sampler",
    "policy_kind",
    "horizon",
    "arch",
    "objective",
    "imitation_dataset",
    "lr",
    "batch",
    "seed",
    "constraint_penalty",
    "lr_schedule",
    "warmup",
    "grad_clip",
    "imitation_iterations",
    "imitation_weight",
    "imitation_tails",
    "imitation_loss",
    "imitation_sobolev",
    "init_from",
    "constraint_method",
    "constraint_margin",
)
#: option name -> TrainSettings field where they differ
SETTING_OF = {"policy_kind": "kind", "horizon": "horizons", "imitation_dataset": "dataset"}


def parse_duration(text: str | None, flag: str = "--time-limit") -> float | None:
    """``90``, ``90s``, ``20m`` or ``1.5h`` -> seconds (``flag`` names the option in errors)."""
    if text is None:
        return None
    scale = {"s": 1, "m": 60, "h": 3600}.get(text[-1:].lower(), None)
    try:
        value = float(text[:-1] if scale else text) * (scale or 1)
    except ValueError:
        raise BadInput(f"{flag} must look like 90, 90s, 20m or 1.5h, got {text!r}") from None
    if not 0 < value < math.inf:
        raise BadInput(f"{flag} must be a positive finite duration, got {text!r}")
    return value


def settings_from_options(opts: dict[str, Any], seed: int) -> TrainSettings:
    pb = get_problem(opts["problem"])
    kind = opts["policy_kind"]
    horizons = parse_int_list(opts["horizon"]) if opts["horizon"] else [pb.N_max]
    return TrainSettings(
        problem=pb.spec,
        sampler=load_spec(opts["sampler"], pb),
        kind=kind,
        arch=parse_arch(opts["arch"]),
        horizons=tuple(horizons),
        objective=opts["objective"],
        balanced_fraction=opts["balanced_fraction"],
        lr=opts["lr"],
        batch=opts["batch"],
        seed=seed,
        dataset=imitation_datasets(opts["imitation_dataset"]),
        constraint_penalty=opts["constraint_penalty"],
        lr_schedule=opts["lr_schedule"],
        warmup=opts["warmup"],
        decay_iterations=opts["iterations"] if opts["lr_schedule"] == "cosine" else 0,
        grad_clip=opts["grad_clip"],
        constraint_method=opts["constraint_method"],
        constraint_margin=opts["constraint_margin"],
        imitation_iterations=opts["imitation_iterations"],
        imitation_weight=opts["imitation_weight"],
        imitation_tails=opts["imitation_tails"],
        imitation_loss=opts["imitation_loss"],
        imitation_sobolev=opts["imitation_sobolev"],
        init_from=initial_checkpoint(opts["init_from"]),
    )


def initial_checkpoint(path: Path | None) -> dict[str, str] | None:
    """``--init-from``: the checkpoint's absolute path and its file's SHA-256 (the run records both)."""
    if path is None:
        return None
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise BadInput(f"--init-from {path}: {err.strerror or err}") from None
    return {"path": str(Path(path).absolute()), "sha256": hashlib.sha256(data).hexdigest()}


def imitation_datasets(paths: tuple[Path, ...] | None) -> str | tuple[str, ...] | None:
    """``--imitation-dataset``, given none, once or several times."""
    names = tuple(os.path.abspath(p) for p in paths or ())  # a resume may run from elsewhere
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise BadInput(f"--imitation-dataset {twice[0]} is given twice (it would weigh double)")
    return None if not names else names[0] if len(names) == 1 else names


def apply_recipe(ctx: click.Context, opts: dict[str, Any]) -> None:
    """Fill ``opts`` from ``--recipe``: every option it sets that the command line does not; its
    values pass the options' own types. A recipe for another problem is refused."""
    try:
        recipe = load_recipe(opts["recipe"])
    except PolicyError as err:
        raise BadInput(str(err)) from None
    given = {k for k in opts if ctx.get_parameter_source(k) == click.core.ParameterSource.COMMANDLINE}
    if "problem" in given:
        name = get_problem(opts["problem"]).name
        if name != recipe.problem:
            raise BadInput(
                f"recipe {opts['recipe']} is for {recipe.problem}, not {name}; drop --problem or --recipe"
            )
    else:
        opts["problem"] = recipe.problem
    params = {p.name: p for p in ctx.command.params}
    for key, value in recipe.train.items():
        name = "policy_kind" if key == "policy" else key.replace("-", "_")
        if name in given:
            continue
        try:
            opts[name] = params[name].type_cast_value(ctx, value)
        except click.BadParameter as err:
            raise BadInput(f"recipe {opts['recipe']}: {key} = {value!r}: {err.message}") from None
    if recipe.warm_start and not opts["imitation_dataset"]:
        args = shlex.join(recipe.dataset_args(recipe.problem, "DATA"))
        raise BadInput(
            f"recipe {opts['recipe']} starts with imitation: build its dataset (harness {args}) "
            "and give it as --imitation-dataset DATA"
        )


def check_resume_options(ctx: click.Context, trainer: Trainer, opts: dict[str, Any]) -> None:
    """A resumed run continues the stored settings; an explicit different one is refused."""
    given = [
        k for k in FIXED_ON_RESUME if ctx.get_parameter_source(k) == click.core.ParameterSource.COMMANDLINE
    ]
    if not given:
        return
    wanted = settings_from_options(opts, opts["seed"]).as_dict()
    stored = trainer.settings.as_dict()
    clash = [k for k in given if wanted[SETTING_OF.get(k, k)] != stored[SETTING_OF.get(k, k)]]
    if clash:
        flags = ", ".join("--" + ("policy" if k == "policy_kind" else k.replace("_", "-")) for k in clash)
        raise BadInput(f"the checkpoint was trained with other {flags}; drop them to resume it exactly")


@click.command()
@problem_option()
@click.option(
    "--recipe",
    help="A training recipe: a TOML file (harness tune writes one) or a shipped name "
    f"({', '.join(shipped()) or 'none yet'}). It sets the problem, the policy and its options; "
    "options given here win over it.",
)
@click.option(
    "--sampler",
    type=click.Path(path_type=Path),
    help="Sampler for x0 and references: a TOML file or a shipped name (default: the problem's own).",
)
@click.option(
    "--policy",
    "policy_kind",
    type=click.Choice(KINDS),
    default="rmpc",
    show_default=True,
    help="rmpc: the recurrent policy; mlp: the fixed-horizon baseline (one network per --horizon); "
    "stepmlp: one MLP taking the horizon k as an input, pi(x, r_1..r_k, k) (GOPS FHADP style), trained "
    "by the same objectives as rmpc: the closest non-recurrent rival.",
)
@click.option(
    "--horizon",
    help="rmpc, stepmlp: N_max (default: the problem's, 15 for the vehicle); mlp: the horizons, "
    "e.g. 5,10,15.",
)
@click.option(
    "--arch",
    default="paper",
    show_default=True,
    help="paper (GRU 128, 4x128 ReLU head), small (GRU 64, 2x64), or gru=64,head=64x2,act=relu "
    "(mlp and stepmlp use the head only).",
)
@click.option(
    "--objective",
    type=click.Choice(OBJECTIVES),
    default="paper",
    show_default=True,
    help="paper: Algorithm 1 as written; balanced: part of each batch restarts at a random step; "
    "imitation: fit the first optimal controls of --imitation-dataset.",
)
@click.option(
    "--imitation-dataset",
    type=click.Path(path_type=Path),
    multiple=True,
    help="Dataset (harness build-dataset) whose u0*^N the imitation objective fits; repeat to pool "
    "several (the sampled one and the states a policy visited: harness dataset visit).",
)
@click.option(
    "--imitation-iterations",
    type=click.IntRange(0),
    default=0,
    show_default=True,
    help="paper, balanced: a warm start of this many imitation iterations on --imitation-dataset "
    "(the certified labels put the policy in the exact solution's basin), then the objective.",
)
@click.option(
    "--imitation-weight",
    type=NONNEGATIVE,
    default=0.0,
    show_default=True,
    help="paper, balanced: the weight of the imitation loss kept beside the objective after the warm start.",
)
@click.option(
    "--imitation-tails/--no-imitation-tails",
    default=False,
    show_default=True,
    help="Imitate every later state of each optimal trajectory too (the tail of an optimal N-step "
    "sequence is optimal for the shorter problem from there): N-1 more labels per solve, at states "
    "the optimal closed loop visits.",
)
@click.option(
    "--init-from",
    type=click.Path(path_type=Path, dir_okay=False),
    default=None,
    help="Start from this checkpoint's weights (same kind, problem, horizon and architecture) with "
    "fresh optimizer moments: fine-tuning, or a round of closed-loop data (harness dataset visit).",
)
@click.option(
    "--imitation-sobolev",
    type=NONNEGATIVE,
    default=0.0,
    show_default=True,
    help="Weight of a Sobolev term beside imitation: the network's derivative along a random "
    "direction in x0 against the labels' du0*/dx0, from the KKT conditions of each certified label "
    "(implicit function theorem; degenerate labels left out). 0: none.",
)
@click.option(
    "--imitation-loss",
    type=click.Choice(IMITATION_LOSSES),
    default="absolute",
    show_default=True,
    help="The imitation loss per control: absolute (e_N's own measure: across a switching surface "
    "of u0* it fits one side, not the midpoint) or squared (runs stored before this option).",
)
@click.option(
    "--balanced-fraction",
    type=click.FloatRange(0, 1),
    default=0.5,
    show_default=True,
    help="Share of each batch that restarts (balanced objective).",
)
@click.option(
    "--constraint-penalty",
    type=NONNEGATIVE,
    default=CONSTRAINT_PENALTY,
    show_default=True,
    help="rho of the path-constraint penalty rho * sum_i sum_j max(0, h_j(x_i, u_{i-1}))^2 added to "
    "the loss (violations shrink like 1/rho; 0: train on the cost alone). No effect without constraints.",
)
@click.option(
    "--constraint-method",
    type=click.Choice(CONSTRAINT_METHODS),
    default="penalty",
    show_default=True,
    help="penalty: the quadratic penalty alone; augmented-lagrangian: plus one multiplier per path "
    "constraint, raised by rho times the mean excess every 50 steps until the rollouts are feasible.",
)
@click.option(
    "--constraint-margin",
    type=NONNEGATIVE,
    default=0.0,
    show_default=True,
    help="Train on the path constraints tightened by this share of their scale (h + margin <= 0), so "
    "the policy keeps clear of them and a safety layer's candidates pass.",
)
@click.option("--lr", type=float, default=2e-4, show_default=True, help="Adam learning rate (the peak one).")
@click.option(
    "--lr-schedule",
    type=click.Choice(SCHEDULES),
    default="constant",
    show_default=True,
    help="constant, or cosine: from --lr down to 1% of it over --iterations (fixed at the first run; "
    "a resumed run past them stays at 1%).",
)
@click.option(
    "--warmup",
    type=click.IntRange(0),
    default=0,
    show_default=True,
    help="Iterations of linear lr warm-up up to --lr (the fast, accurate run uses 100).",
)
@click.option(
    "--grad-clip",
    type=NONNEGATIVE,
    default=GRAD_CLIP,
    show_default=True,
    help="Clip each step's gradient norm at this (0: no clipping). The rollout loss is divided by the "
    "problem's cost scale, so ~1 is a sensible norm on every problem.",
)
@click.option(
    "--batch", type=click.IntRange(1, 1_000_000), default=256, show_default=True, help="Batch size."
)
@click.option(
    "--iterations", type=click.IntRange(1), default=10000, show_default=True, help="Total iterations per run."
)
@click.option("--time-limit", help="Stop each run after this long (90s, 20m, 1h); the checkpoint is kept.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the first run.")
@click.option(
    "--runs",
    type=click.IntRange(1, 1000),
    default=1,
    show_default=True,
    help="Runs with seeds seed, seed+1, ...",
)
@click.option(
    "--eval-dataset",
    type=click.Path(path_type=Path),
    help="Dataset (harness dataset) to compute e_N per horizon on every --eval-every iterations.",
)
@click.option("--eval-every", type=click.IntRange(1), default=250, show_default=True, help="Log period.")
@click.option(
    "--log", "log_path", type=click.Path(path_type=Path), help="JSON Lines training log (default: OUT.jsonl)."
)
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    help="Checkpoint path (default checkpoints/KIND-PROBLEM.pt; -runR is added for several runs).",
)
@click.option(
    "--resume",
    type=click.Path(path_type=Path),
    help="Continue this checkpoint exactly (weights, optimizer, RNG, iteration count).",
)
@click.option(
    "--checkpoint-every", type=click.IntRange(1), default=500, show_default=True, help="Save period."
)
@threads_option(
    "torch threads. 1 by default: a GRU-64 step is many small ops, so on 2 cores a second thread "
    "gained <= 10% when idle and ran 5x slower at load 3 (20x at load 6) when other jobs held a core."
)
@click.option(
    "--workers",
    type=click.IntRange(1, MAX_PROCESSES),
    default=1,
    show_default=True,
    help="Train --runs in this many processes at once (each with --threads threads).",
)
@click.pass_context
def train(ctx: click.Context, **opts: Any) -> None:
    """Train a policy by minimising the MPC cost through the differentiable dynamics.

    \b
    Paper set-up:   harness train --arch paper --objective paper
    Fast, accurate: harness train --arch small --objective balanced --lr 1e-2 --batch 128
                      --lr-schedule cosine --warmup 100 --iterations 3000

    On 2 quiet cores (1 thread, ~10 it/s) the fast, accurate run reached max e_N <= 1% over
    N = 1..15 on 400 held-out vehicle points after 50 s and <= 0.5% after 145 s (seeds 1 and 2:
    600-750 and 1350-1500 iterations), ending at 0.32%; the older --lr 1e-3 at batch 256 was
    at 1.2% after 3 minutes. The cosine decay matters: at a constant 1e-2, e_N swung back up.

    Writes a checkpoint (weights + JSON config, loadable as rmpc:PATH, mlp:PATH or stepmlp:PATH)
    and a JSON Lines log with the loss, the gradient norm, the share of saturated outputs and,
    with --eval-dataset, e_N per horizon over wall time. A run that stops learning (its outputs
    frozen or saturated over three records) says so in the log and in its summary.

    Exit codes: 0 trained, 1 a run stalled (its checkpoint and log are kept), 2 bad input or a
    diverged run.
    """
    quiet = bool((ctx.obj or {}).get("quiet"))
    if opts["recipe"] is not None:
        if opts["resume"] is not None:
            raise BadInput("--resume continues the checkpoint's own settings; drop --recipe")
        apply_recipe(ctx, opts)
    time_limit = parse_duration(opts["time_limit"])
    try:
        if opts["resume"] is not None:
            if opts["runs"] != 1:
                raise BadInput("--resume continues one run; drop --runs")
            if opts["init_from"] is not None:
                raise BadInput("--resume continues a run from its own checkpoint; drop --init-from")
            named = ctx.get_parameter_source("problem") == click.core.ParameterSource.COMMANDLINE
            trainer = Trainer.resume(opts["resume"], problem=opts["problem"] if named else None)
            check_resume_options(ctx, trainer, opts)
            trainers = [trainer]
            base = opts["out"] or opts["resume"]
            outs = [base]
        else:
            trainers = [
                Trainer(settings_from_options(opts, opts["seed"] + r), progress=not quiet)
                for r in range(opts["runs"])
            ]
            loss_given = ctx.get_parameter_source("imitation_loss") == click.core.ParameterSource.COMMANDLINE
            if loss_given and not trainers[0].settings.imitates:
                raise BadInput("--imitation-loss is the imitation objective's: it needs --imitation-dataset")
            kind, name = opts["policy_kind"], trainers[0].problem.name
            base = opts["out"] or Path("checkpoints") / f"{kind}-{name}.pt"
            outs = run_paths(base, opts["runs"])
    except OSError as err:
        raise BadInput(str(err)) from None
    log_path = opts["log_path"] or base.with_suffix(".jsonl")
    outcomes = train_runs(
        trainers,
        outs,
        iterations=opts["iterations"],
        log_path=log_path,
        append_log=opts["resume"] is not None,
        time_limit=time_limit,
        evaluator_path=opts["eval_dataset"],
        eval_every=opts["eval_every"],
        checkpoint_every=opts["checkpoint_every"],
        threads=opts["threads"],
        workers=opts["workers"],
        quiet=quiet,
    )
    for outcome in outcomes:
        if not outcome.failed:
            click.echo(outcome.note)
    failed = [o.note for o in outcomes if o.failed]
    if failed:
        raise BadInput("; ".join(failed))
    click.echo(f"log: {log_path}")
    stalled = [o.run for o in outcomes if o.stalled]
    if stalled:
        click.echo(f"stalled: run(s) {', '.join(map(str, stalled))} stopped learning (see above)", err=True)
        ctx.exit(1)
