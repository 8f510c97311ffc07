"""``harness tune``: a budgeted search for a training recipe (optuna TPE with pruning)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import click
from harness.policies.base import PolicyError
from harness.policies.recipes import FAMILIES, dump_recipe

from harness.checks.policy_error import ERROR_FROM
from harness.cliutil import BadInput, problem_option, threads_option
from harness.commands.train import parse_duration, settings_from_options, train
from harness.experiments.tuning import ClosedLoop, Study, best_recipe, search, search_code
from harness.io import OutputError, writable_dir, writable_file, write_atomic
from harness.problems import get_problem


def dataset_digests(eval_path: Path, imitation_path: Path | None, problem: Any) -> list[str]:
    """The datasets' content hashes (checked as loaded, and for ``problem``); the held-out one must
    not be imitated."""
    from harness.dataset import load_dataset
    from harness.errors import HarnessError

    digests = []
    for flag, path in (("--eval-dataset", eval_path), ("--imitation-dataset", imitation_path)):
        if path is None:
            continue
        try:
            data = load_dataset(path)
        except HarnessError as err:
            raise BadInput(str(err).splitlines()[0]) from None
        if data.problem.spec != problem.spec:
            raise BadInput(f"{flag} {path} is for {data.problem.name}, not {problem.name} (its spec differs)")
        digests.append(data.content_hash)
    if len(digests) == 2 and digests[0] == digests[1]:
        raise BadInput(
            "--eval-dataset and --imitation-dataset are the same data: trials are scored on held-out points"
        )
    return digests


def settings_maker(ctx: click.Context, problem: str) -> Any:
    """Recipe options (long names) -> TrainSettings, through the train command's own option types
    and defaults, so a tuned recipe trains exactly as ``harness train --recipe`` will."""
    params = {p.name: p for p in train.params}
    defaults = train.make_context("train", [], parent=ctx, resilient_parsing=True).params

    def make(options: dict[str, Any], seed: int) -> Any:
        opts = {**defaults, "problem": problem}
        for key, value in options.items():
            name = "policy_kind" if key == "policy" else key.replace("-", "_")
            opts[name] = params[name].type_cast_value(ctx, value) if value is not None else None
        return settings_from_options(opts, seed)

    return make


def imitation_table(path: Path) -> dict[str, Any]:
    """The build-dataset options that rebuild an imitation dataset (its size, seed and horizons);
    a dataset built from --points cannot be rebuilt by a recipe (:class:`BadInput`)."""
    from harness.dataset import load_dataset

    spec = load_dataset(path).manifest["spec"]
    if "samples" not in spec or "seed" not in spec:
        raise BadInput(
            f"--imitation-dataset {path} was built from --points: a recipe's warm start is rebuilt by "
            "build-dataset --samples --seed, so tune from a sampled dataset (pool the visited one in train)"
        )
    n = spec["horizons"]
    horizons = f"{n[0]}-{n[-1]}" if n == list(range(n[0], n[-1] + 1)) else ",".join(map(str, n))
    return {"samples": spec["samples"], "seed": spec["seed"], "horizons": horizons}


@click.command()
@problem_option()
@click.option(
    "--family",
    type=click.Choice(list(FAMILIES)),
    default="rmpc-balanced",
    show_default=True,
    help="The policy family: a kind and its objective (rmpc-balanced, rmpc-paper, stepmlp, mlp).",
)
@click.option(
    "--budget",
    default="20m",
    show_default=True,
    help="Trial time of the whole study (90s, 20m, 1h), summed over its trials and its reruns: a "
    "rerun spends what is left (on one worker, the wall time of the search).",
)
@click.option(
    "--trials", type=click.IntRange(1), help="Stop after this many trials (default: when the budget ends)."
)
@click.option(
    "--iterations", type=click.IntRange(1), default=3000, show_default=True, help="Iterations per trial."
)
@click.option(
    "--trial-time",
    default="10m",
    show_default=True,
    help="Wall-time cap per trial (a recipe must train in it).",
)
@click.option(
    "--eval-dataset",
    type=click.Path(path_type=Path),
    required=True,
    help="Held-out dataset whose e_N scores the trials (not the one they imitate).",
)
@click.option(
    "--imitation-dataset",
    type=click.Path(path_type=Path),
    help="Training dataset for the imitation warm start (then the search decides whether to use it).",
)
@click.option("--eval-every", type=click.IntRange(1), default=250, show_default=True, help="Report period.")
@click.option(
    "--seed",
    type=click.IntRange(0, 2**32 - 1),
    default=0,
    show_default=True,
    help="Seed of the sampler and of every trial.",
)
@click.option(
    "--initial-states",
    type=click.IntRange(0, 1000),
    default=10,
    show_default=True,
    help="Closed-loop initial states of a trial's score (drawn with seed 1000 + --seed, never verify's "
    "default seed; 0: score on the open-loop gates only). Exact MPC's loops are cached after the first.",
)
@click.option(
    "--steps", type=click.IntRange(1, 100_000), default=100, show_default=True, help="Closed-loop steps."
)
@threads_option("torch threads per trial (1, as the suite trains: two searches share 2 cores).")
@click.option(
    "--scheduler", help="Dask scheduler address: trials run on its workers (they must see --study)."
)
@click.option(
    "--study",
    type=click.Path(path_type=Path),
    help="Folder of the study's journal (default: OUT's name + .study); a rerun continues it.",
)
@click.option(
    "--out", type=click.Path(path_type=Path), required=True, help="The recipe file to write (TOML)."
)
@click.pass_context
def tune(ctx: click.Context, **opts: Any) -> None:
    """Search the training options of one policy family on one problem; write the best as a recipe.

    \b
    harness tune --problem cartpole --family rmpc-balanced --budget 20m \\
        --eval-dataset data/cartpole-eval --imitation-dataset data/cartpole-train --out cartpole.toml
    harness train --recipe cartpole.toml --imitation-dataset data/cartpole-train

    The first trial trains a prior recipe, the same for every family (imitation of the labels,
    then the family's objective); each later one draws its options by optuna's TPE sampler. A
    trial is scored by the worst of verify's gates, each over its threshold: on the held-out
    dataset max e_N over N >= 5 over 2% and the largest mean Bellman gap over 5%, and in closed
    loop (--initial-states states of a seed of its own, at the suite's gated cycle counts; behind
    the safety layer for the family the suite deploys so on a problem with path constraints) the
    largest |L/L_mpc - 1| over 5%; <= 1 passes all three. Exact MPC's loops are solved before the
    first trial, outside the budget. The median pruner stops trials that fall behind; a stalled
    or diverged one, or one whose options cannot train on the data, is pruned. A trial trains on
    --threads threads, as the suite's training does. Give every family the same --budget to
    compare them fairly.
    """
    pb = get_problem(opts["problem"])
    if pb.spec != get_problem(pb.name).spec:
        raise BadInput(
            f"tune searches a problem at its defaults: a recipe names {pb.name}, not its parameters "
            f"({opts['problem']})"
        )
    budget = parse_duration(opts["budget"], "--budget")
    trial_time = parse_duration(opts["trial_time"], "--trial-time")
    for name in ("eval_dataset", "imitation_dataset"):
        path = opts[name]
        if path is not None and not Path(path).is_dir():
            raise BadInput(f"--{name.replace('_', '-')} {path} is not a dataset folder")
    out: Path = opts["out"]
    try:
        writable_file(out, "recipe file --out")
    except OutputError as err:
        raise BadInput(str(err)) from None
    imitation = imitation_table(opts["imitation_dataset"]) if opts["imitation_dataset"] else {}
    digests = dataset_digests(opts["eval_dataset"], opts["imitation_dataset"], pb)
    folder = opts["study"] or out.with_name(out.stem + ".study")
    try:
        writable_dir(folder, "study folder --study")
    except OutputError as err:
        raise BadInput(str(err)) from None
    # a rerun continues the study only with the same settings and data: they name it
    key = [
        pb.name,
        opts["family"],
        opts["seed"],
        opts["iterations"],
        opts["eval_every"],
        trial_time,
        opts["initial_states"],
        opts["steps"],
        opts["threads"],
        *digests,
        search_code(),
    ]
    study_name = (
        f"{pb.name}-{opts['family']}-seed{opts['seed']}-" + hashlib.sha256(str(key).encode()).hexdigest()[:10]
    )
    spec = Study(
        problem=pb,
        family=opts["family"],
        settings=settings_maker(ctx, opts["problem"]),
        eval_dataset=opts["eval_dataset"],
        imitation_dataset=opts["imitation_dataset"],
        iterations=opts["iterations"],
        budget_s=budget,
        trial_time_s=trial_time,
        error_from=ERROR_FROM.default,
        eval_every=opts["eval_every"],
        seed=opts["seed"],
        trials=opts["trials"],
        threads=opts["threads"],
        closed_loop=ClosedLoop(opts["initial_states"], opts["steps"], 1000 + opts["seed"])
        if opts["initial_states"]
        else None,
        folder=folder,
        echo=click.echo,
    )
    client = None
    if opts["scheduler"]:
        from harness.parallel import connect

        client = connect(opts["scheduler"])
    try:
        study = search(spec, folder, study_name, client)
        recipe = best_recipe(study, spec, imitation)
        text = dump_recipe(recipe)
    except PolicyError as err:
        raise BadInput(str(err)) from None
    finally:
        if client is not None:
            client.close()
    write_atomic(out, text.encode())
    found = recipe.found
    click.echo(
        f"best score {found['score']:.2f} in trial {found['trial']}: max e_N (N >= {spec.error_from}) "
        f"{found['max_e_N']:.2%}, Bellman gap {found['bellman_gap']:.2%}, closed-loop |L/L_mpc - 1| "
        + (f"{found['cost_excess']:.2%}" if "cost_excess" in found else "not scored (--initial-states 0)")
        + " (<= 1 passes every gate scored)"
    )
    click.echo(f"recipe: {out} (study: {folder})")
