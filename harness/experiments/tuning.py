"""Recipes found by search: a budgeted optuna study of ``harness train``'s options.

Each trial trains one policy of a fixed family (kind and objective) with options drawn by
optuna's TPE sampler (seeded), and is scored by how far it is from passing verify's gates: the
largest of its largest ``e_N`` over the gated horizons (``N >= error_from``) over the e_N gate,
its largest mean Bellman gap ``V/V* - 1`` (the cost of its shrinking-horizon rollout, every
horizon) over the Bellman gate, and its largest closed-loop ``|L/L_mpc - 1|`` at the gated cycle
counts over the closed-loop gate (:class:`ClosedLoop`; behind the safety layer on a problem
with path constraints). A score <= 1 passes all three; a policy that imitates the first
controls well but whose own rollouts or loops cost more is not the best. Every evaluation's
``e_N`` ratio is reported to the trial, so the median pruner stops a trial that is worse than
the median of the earlier trials at the same iteration: most of the budget goes to the
promising ones. A trial that diverges or stalls (:mod:`harness.policies.health`) is pruned with
its reason.

The first trial of every study is the same prior point (:data:`PRIOR`), whatever the family;
TPE's own draws follow. The search space (:func:`suggest`) covers the learning rate and its
schedule, the batch, the architecture, the balanced objective's restart share, gradient
clipping, the imitation warm start, its weight, tails and loss (with an imitation dataset) and,
on a problem with path constraints, the constraint method, penalty and margin. Every family
searches the same space over the same budget, so the comparison between families stays fair.

Trials run here one after the other, or with a Dask scheduler as cluster tasks that share the
study through optuna's journal file (the workers must see the study's folder: a LocalCluster or a
shared file system).
"""

from __future__ import annotations

import math
import os
import socket
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import torch

from harness.checks.bellman_policy import MAX_COST_GAP, rollout_gaps
from harness.checks.closed_loop import COST_FROM, MAX_COST_RATIO
from harness.checks.policy_error import MAX_ERROR
from harness.dataset import load_dataset
from harness.policies.base import PolicyError
from harness.policies.recipes import FAMILIES, Recipe, family_options
from harness.policies.training import Evaluator, Trainer, TrainSettings
from harness.problems import Problem

#: the architectures a study chooses from
ARCHES = ("small", "gru=32,head=32x2", "gru=128,head=128x2")
#: warm-start lengths a study chooses from, as shares of the trial's iterations
WARM_SHARES = (0.0, 0.1, 0.25, 0.5, 0.9)
#: the first trial of every study, the same for every family so that none starts from a better
#: point: imitate the exact labels (tails included) for 90% of the run, then train on the family's
#: objective with the labels kept, on the largest network; train's defaults elsewhere. A study
#: uses the entries it searches (the imitation ones with an imitation dataset, the constraint
#: ones on a problem with path constraints).
PRIOR: dict[str, Any] = {
    "arch": "gru=128,head=128x2", "lr": 1e-3, "lr-schedule": "cosine", "warmup": 100, "batch": 128,
    "grad-clip": 1.0, "balanced-fraction": 0.5,
    "warm-share": 0.9, "imitation-weight": 1.0, "imitation-tails": True, "imitation-loss": "absolute",
    "constraint-method": "augmented-lagrangian", "constraint-penalty": 1e3, "constraint-margin": 0.0,
}  # fmt: skip
#: the trials that count: finished, scored or pruned (a failed one was killed or broke)
SCORED = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
IMITATION_PARAMS = ("warm-share", "imitation-weight", "imitation-tails", "imitation-loss")
CONSTRAINT_PARAMS = ("constraint-method", "constraint-penalty", "constraint-margin")


def suggest(
    trial: optuna.Trial, family: str, problem: Problem, imitation: bool, iterations: int
) -> dict[str, Any]:
    """One trial's ``harness train`` options (recipe long names) for ``family`` on ``problem``."""
    opts: dict[str, Any] = {
        "arch": trial.suggest_categorical("arch", ARCHES),
        "lr": trial.suggest_float("lr", 1e-4, 3e-2, log=True),
        "lr-schedule": trial.suggest_categorical("lr-schedule", ["constant", "cosine"]),
        # a warm-up is at most a tenth of the run (a longer one never reaches the recorded lr)
        "warmup": min(trial.suggest_categorical("warmup", [0, 100]), iterations // 10),
        "batch": trial.suggest_categorical("batch", [64, 128, 256]),
        "grad-clip": trial.suggest_float("grad-clip", 0.1, 10.0, log=True),
        "iterations": iterations,
    }
    if FAMILIES[family]["objective"] == "balanced":
        opts["balanced-fraction"] = trial.suggest_float("balanced-fraction", 0.0, 1.0)
    if imitation:
        share = trial.suggest_categorical("warm-share", WARM_SHARES)
        opts["imitation-iterations"] = int(share * iterations)
        opts["imitation-weight"] = trial.suggest_categorical("imitation-weight", [0.0, 0.1, 1.0])
        if opts["imitation-iterations"] or opts["imitation-weight"]:
            opts["imitation-tails"] = trial.suggest_categorical("imitation-tails", [False, True])
            opts["imitation-loss"] = trial.suggest_categorical("imitation-loss", ["absolute", "squared"])
    if problem.n_h:
        opts["constraint-method"] = trial.suggest_categorical(
            "constraint-method", ["penalty", "augmented-lagrangian"]
        )
        opts["constraint-penalty"] = trial.suggest_float("constraint-penalty", 10.0, 1e4, log=True)
        opts["constraint-margin"] = trial.suggest_float("constraint-margin", 0.0, 0.05)
    return opts


@dataclass(frozen=True)
class ClosedLoop:
    """The closed loops of a trial's score: verify's closed-loop check at the suite's gated cycle
    counts, from initial states of a seed of their own (the suite verifies from seed 1, so a
    recipe is never chosen on the states it is judged on)."""

    initial_states: int = 10
    steps: int = 100
    seed: int = 1000


@dataclass
class Study:
    """What one search is: the family and problem, its data, its budget."""

    problem: Problem
    family: str
    #: ``harness train`` options -> TrainSettings (the train command's own mapping, defaults included)
    settings: Callable[[dict[str, Any], int], TrainSettings]
    eval_dataset: Path
    imitation_dataset: Path | None
    iterations: int
    budget_s: float
    trial_time_s: float
    error_from: int = 5
    eval_every: int = 250
    seed: int = 0
    trials: int | None = None
    #: torch threads of a trial (set in the process that runs it, here or on a Dask worker)
    threads: int = 1
    #: the closed-loop part of the score (None: open-loop gates only); its verify reports go to
    #: ``reports/TRIAL`` below ``folder``
    closed_loop: ClosedLoop | None = ClosedLoop()
    folder: Path | None = None
    #: progress lines (one per finished trial)
    echo: Callable[[str], None] = print

    def objective(self, trial: optuna.Trial) -> float:
        opts = suggest(trial, self.family, self.problem, self.imitation_dataset is not None, self.iterations)
        trial.set_user_attr("options", opts)
        options = {**family_options(self.family, self.problem.N_max), **opts}
        settings = self.settings(
            {
                **options,
                "imitation-dataset": [str(self.imitation_dataset)]
                if opts.get("imitation-iterations") or opts.get("imitation-weight")
                else None,
            },
            self.seed,
        )
        torch.set_num_threads(self.threads)
        trial.set_user_attr("pid", os.getpid())  # set first: a rerun tells a killed run's trial by it
        trial.set_user_attr("host", socket.gethostname())
        try:
            trainer = Trainer(settings)
        # options this data cannot train (an mlp bank without tails on N = 5, 10, ...)
        except PolicyError as err:
            raise pruned(trial, f"cannot train: {err}") from None
        held_out = load_dataset(self.eval_dataset, problem=trainer.problem)  # read once per trial
        evaluator = Evaluator.from_data(held_out, trainer.problem, path=str(self.eval_dataset))
        scores: list[float] = []

        def report(rec: dict[str, Any]) -> None:
            if "e_N" not in rec:
                return
            gated = [e for n, e in rec["e_N"].items() if int(n) >= self.error_from] or list(
                rec["e_N"].values()
            )
            score = max(gated)
            scores.append(score)
            trial.report(score / MAX_ERROR.default, rec["iteration"])
            if rec.get("status") == "stalled":
                raise pruned(trial, f"stalled at iteration {rec['iteration']}")
            if trial.should_prune():
                at = rec["iteration"]
                raise pruned(trial, f"behind the median at iteration {at} (max e_N {score:.2%})")

        try:
            result = trainer.run(
                self.iterations, time_limit=self.trial_time_s, evaluator=evaluator,
                eval_every=self.eval_every, log=report, quiet=True,
            )  # fmt: skip
        except PolicyError as err:  # diverged
            raise pruned(trial, str(err)) from None
        if result.stopped == "time-limit":  # a recipe must train in --trial-time, as scored
            cut = f"cut by the trial time at iteration {trainer.iteration} of {self.iterations}"
            raise pruned(trial, cut)
        if not scores:
            return math.inf
        policy = trainer.policy()
        gap = bellman_gap(policy, held_out, trainer.problem)
        loop = self.closed_loop
        excess = math.nan  # not scored
        if loop is not None:
            out = (self.folder or Path(".")) / "reports" / f"trial-{trial.number}"
            excess = closed_loop_excess(policy, held_out, loop, out, safe=deployed_safe(self.family))
        trial.set_user_attr("wall_s", trainer.wall_s)
        trial.set_user_attr("threads", torch.get_num_threads())
        trial.set_user_attr("stopped", result.stopped)
        trial.set_user_attr("max_e_N", scores[-1])
        trial.set_user_attr("bellman_gap", gap)
        terms = [scores[-1] / MAX_ERROR.default, gap / MAX_COST_GAP.default]
        if not math.isnan(excess):
            trial.set_user_attr("cost_excess", excess)
            terms.append(excess / MAX_COST_RATIO.default)
        return max(terms)


def pruned(trial: optuna.Trial, why: str) -> optuna.TrialPruned:
    """The exception that prunes ``trial``, with ``why`` kept in the journal for the progress line."""
    trial.set_user_attr("pruned", why[:200])
    return optuna.TrialPruned(why)


def bellman_gap(policy: Any, data: Any, problem: Problem) -> float:
    """The largest mean ``V/V* - 1`` over a loaded dataset's horizons of ``policy``'s shrinking-horizon
    rollout (verify's Bellman check, without its intervals); inf where a rollout is not finite."""
    worst = 0.0
    for n in sorted(data.cost):
        if n > policy.max_cycles:
            continue
        _, usable, finite, gap = rollout_gaps(policy, data, problem, n)
        if gap.size:
            worst = max(worst, float(np.mean(gap)) if np.all(finite[usable]) else math.inf)
    return worst


def gated_cycles(problem: Problem) -> list[int]:
    """The suite's cycle counts that verify's closed-loop gate covers."""
    from harness.experiments.suite import cycles

    return [c for c in cycles(problem) if c >= COST_FROM.default]


def deployed_safe(family: str) -> bool:
    """Whether the suite deploys ``family`` behind the safety layer on a problem with path constraints."""
    from harness.experiments.suite import SAFE_ROWS

    return family in SAFE_ROWS.values()


def closed_loop_excess(policy: Any, data: Any, loop: ClosedLoop, out: Path, safe: bool = True) -> float:
    """The largest ``|L_policy/L_mpc - 1|`` (ratio of the means) over :func:`gated_cycles`, by verify's
    closed-loop check (report in ``out``; exact MPC's loops come from the shared MPC cache after the
    first trial); inf where a loop is not finite. With ``safe``, on a problem with path constraints
    the policy runs behind the safety layer: the row the suite judges such a problem by."""
    from harness.experiments.suite import SAFETY_LAYER
    from harness.policies.safety import LAYERS, safety_layer
    from harness.verification import verify

    if safe and data.problem.n_h:
        policy = safety_layer(policy, project=LAYERS[SAFETY_LAYER])
    report = verify(
        policy, data, checks="closed_loop", out=out, cycles=gated_cycles(data.problem),
        initial_states=loop.initial_states, steps=loop.steps, seed=loop.seed, workers=1, progress=False,
    )  # fmt: skip
    ratios = [row["ratio"] for row in report.sections["closed_loop"].details["cycles"]]
    return max((abs(r - 1.0) if math.isfinite(r) else math.inf for r in ratios), default=0.0)


def search_code() -> str:
    """SHA-256 of the code a trial's score depends on (this search, verify, its checks and simulation,
    the suite's cycle counts, the policies):
    a study names itself by it, so trials scored by other code are never mixed into a rerun."""
    import hashlib

    import harness
    import harness.policies as policies

    root = Path(harness.__file__).parent
    scorer = [root / "verification.py", root / "simulation.py", root / "experiments" / "suite.py"]
    scorer += sorted((root / "checks").glob("*.py"))
    h = hashlib.sha256()
    for path in [Path(__file__), *scorer, *sorted(Path(policies.__file__).parent.glob("*.py"))]:
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def study_storage(folder: Path) -> optuna.storages.BaseStorage:
    """The study's journal file in ``folder`` (shared by every trial, here or on cluster workers)."""
    folder.mkdir(parents=True, exist_ok=True)
    backend = optuna.storages.journal.JournalFileBackend(str(folder / "study.journal"))
    return optuna.storages.JournalStorage(backend)


def prior(spec: Study) -> dict[str, Any]:
    """:data:`PRIOR`'s entries that ``spec``'s search space has."""
    drop = (() if spec.imitation_dataset is not None else IMITATION_PARAMS) + (
        () if spec.problem.n_h else CONSTRAINT_PARAMS
    )
    if FAMILIES[spec.family]["objective"] != "balanced":
        drop += ("balanced-fraction",)
    return {k: v for k, v in PRIOR.items() if k not in drop}


def make_study(spec: Study, folder: Path, name: str) -> optuna.Study:
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(seed=spec.seed, n_startup_trials=5)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=spec.eval_every)
    return optuna.create_study(
        study_name=name, storage=study_storage(folder), sampler=sampler, pruner=pruner,
        direction="minimize", load_if_exists=True,
    )  # fmt: skip


def run_trials(spec: Study, folder: Path, name: str, trials: int) -> None:
    """Run ``trials`` trials of the study in this process (a cluster task runs one)."""
    study = make_study(spec, folder, name)
    study.optimize(spec.objective, n_trials=trials, catch=())


def spent_s(study: optuna.Study) -> float:
    """The trial time a study has used, over every run of it (its finished trials)."""
    return sum(
        (t.datetime_complete - t.datetime_start).total_seconds()
        for t in study.trials
        if t.state in SCORED and t.datetime_start is not None and t.datetime_complete is not None
    )


def warm_mpc_cache(spec: Study, folder: Path) -> None:
    """Solve exact MPC's closed loops of the score before the first trial (the zero policy's loop
    beside them): they are cached by content, so no trial, and no family, pays for them out of its
    budget (the first trial on the chain spent 20 of its 24 minutes there)."""
    if spec.closed_loop is None:
        return
    from harness.policies import load_policy

    held_out = load_dataset(spec.eval_dataset, problem=spec.problem)
    closed_loop_excess(
        load_policy("zero", spec.problem), held_out, spec.closed_loop, folder / "reports" / "mpc"
    )


def alive(pid: Any) -> bool:
    """Whether process ``pid`` runs on this machine."""
    if not isinstance(pid, int):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def search(spec: Study, folder: Path, name: str, client: Any = None) -> optuna.Study:
    """Trials until the study's trial time reaches the budget (or it has ``spec.trials``); on
    ``client`` (Dask), as many at once as it has workers. The budget counts every run of the study
    (its journal stays in ``folder``): a rerun after a crash spends only what is left, so every
    study of a campaign gets the same budget however often it was interrupted."""
    study = make_study(spec, folder, name)
    if client is None:  # a trial still running here whose process is gone was left by a killed run
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            if t.user_attrs.get("host") == socket.gethostname() and not alive(t.user_attrs.get("pid")):
                study.tell(t.number, state=optuna.trial.TrialState.FAIL)  # not counted in the budget
    # the prior first (again, if it was the trial killed)
    if not any(t.state in (*SCORED, optuna.trial.TrialState.WAITING) for t in study.trials):
        study.enqueue_trial(prior(spec))
    warm_mpc_cache(spec, folder)
    done = lambda: len([t for t in study.trials if t.state in SCORED])  # noqa: E731
    while spent_s(study) < spec.budget_s and (spec.trials is None or done() < spec.trials):
        if client is None:
            study.optimize(spec.objective, n_trials=1, catch=())
        else:
            width = max(1, len(client.scheduler_info().get("workers", {})))
            futures = [client.submit(run_trials, spec, folder, name, 1, pure=False) for _ in range(width)]
            client.gather(futures)
        last = study.trials[-1]
        spec.echo(trial_line(last, study))
    return study


def trial_line(trial: optuna.trial.FrozenTrial, study: optuna.Study) -> str:
    """One progress line: the trial's state, score and the best so far."""
    best = (
        next((t for t in study.best_trials), None) if any(t.value is not None for t in study.trials) else None
    )
    best_text = f"; best {best.value:.2f} (trial {best.number})" if best else ""
    if trial.state == optuna.trial.TrialState.PRUNED:
        why = trial.user_attrs.get("pruned", "no reason recorded")
        return f"trial {trial.number}: pruned, {why}{best_text}"
    if trial.value is None:
        return f"trial {trial.number}: {trial.state.name.lower()}{best_text}"
    attrs = trial.user_attrs
    e, gap = attrs.get("max_e_N", math.nan), attrs.get("bellman_gap", math.nan)
    loop = f"{attrs['cost_excess']:.2%}" if "cost_excess" in attrs else "not scored"
    return (
        f"trial {trial.number}: {trial.state.name.lower()}, score {trial.value:.2f} (max e_N {e:.2%}, "
        f"Bellman gap {gap:.2%}, closed-loop |L/L*-1| {loop}; <= 1 passes all){best_text}"
    )


def best_recipe(study: optuna.Study, spec: Study, imitation: dict[str, Any]) -> Recipe:
    """The best trial's options as a recipe, with how they were found."""
    complete = [
        t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and math.isfinite(t.value)
    ]
    if not complete:
        raise PolicyError("no trial finished within the budget: give a longer --budget or fewer --iterations")
    best = min(complete, key=lambda t: t.value)
    states = [t.state for t in study.trials]
    options = best.user_attrs.get("options")
    if not isinstance(options, dict):  # the journal is a data file
        raise PolicyError(f"study journal: trial {best.number} has no options table")
    train = {**family_options(spec.family, spec.problem.N_max), **options}
    found = {
        "score": round(best.value, 6),
        "max_e_N": round(best.user_attrs["max_e_N"], 6),
        "bellman_gap": round(best.user_attrs["bellman_gap"], 6),
        **(
            {"cost_excess": round(best.user_attrs["cost_excess"], 6)}
            if "cost_excess" in best.user_attrs
            else {}
        ),
        "error_from": spec.error_from,
        "trial": best.number,
        "trials": len(states),
        "pruned": states.count(optuna.trial.TrialState.PRUNED),
        "budget_s": round(spec.budget_s),
        "spent_s": round(spent_s(study)),
        "train_s": round(best.user_attrs.get("wall_s", 0.0), 1),
        "sampler": "optuna TPE, median pruner",
        "eval_dataset": spec.eval_dataset.name,
    }
    return Recipe(
        spec.problem.name,
        spec.family,
        train,
        imitation if train.get("imitation-iterations") or train.get("imitation-weight") else {},
        found,
    )
