"""Recipes found by search: a budgeted optuna study of ``harness train``'s options.

Each trial trains one policy of a fixed family (kind and objective) with options drawn by
optuna's TPE sampler (seeded), and is scored by how far it is from passing verify's two
open-loop gates on the held-out dataset: the larger of its largest ``e_N`` over the gated
horizons (``N >= error_from``) over the e_N gate, and its largest mean Bellman gap ``V/V* - 1``
(the cost of its shrinking-horizon rollout, every horizon) over the Bellman gate. A score
<= 1 passes both; a policy that imitates the first controls well but whose own rollouts cost
more is not the best. Every evaluation's ``e_N`` ratio is reported to the trial, so the median
pruner stops a trial that is worse than the median of the earlier trials at the same
iteration: most of the budget goes to the promising ones. A trial that diverges or
stalls (:mod:`harness.policies.health`) is pruned with its reason.

The search space (:func:`suggest`) covers the learning rate and its schedule, the batch, the
architecture, the balanced objective's restart share, gradient clipping, the imitation warm
start, its weight, tails and loss (with an imitation dataset) and, on a problem with path constraints, the
constraint method, penalty and margin. Every family searches the same space over the same
budget, so the comparison between families stays fair.

Trials run here one after the other, or with a Dask scheduler as cluster tasks that share the
study through optuna's journal file (the workers must see the study's folder: a LocalCluster or a
shared file system).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from harness.checks.bellman_policy import MAX_COST_GAP, rollout_gaps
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
    #: progress lines (one per finished trial)
    echo: Callable[[str], None] = print
    results: list[dict[str, Any]] = field(default_factory=list)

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
        trainer = Trainer(settings)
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
                raise optuna.TrialPruned(f"stalled at iteration {rec['iteration']}")
            if trial.should_prune():
                raise optuna.TrialPruned(f"pruned at iteration {rec['iteration']} (max e_N {score:.2%})")

        try:
            result = trainer.run(
                self.iterations, time_limit=self.trial_time_s, evaluator=evaluator,
                eval_every=self.eval_every, log=report, quiet=True,
            )  # fmt: skip
        except PolicyError as err:  # diverged
            raise optuna.TrialPruned(str(err)) from None
        if result.stopped == "time-limit":  # a recipe must train in --trial-time, as scored
            cut = f"cut by the trial time at iteration {trainer.iteration} of {self.iterations}"
            raise optuna.TrialPruned(cut)
        if not scores:
            return math.inf
        gap = bellman_gap(trainer.policy(), held_out, trainer.problem)
        trial.set_user_attr("wall_s", trainer.wall_s)
        trial.set_user_attr("pid", os.getpid())
        trial.set_user_attr("stopped", result.stopped)
        trial.set_user_attr("max_e_N", scores[-1])
        trial.set_user_attr("bellman_gap", gap)
        return max(scores[-1] / MAX_ERROR.default, gap / MAX_COST_GAP.default)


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


def search_code() -> str:
    """SHA-256 of the code a trial's score depends on (this search's and the policies' sources):
    a study names itself by it, so trials scored by other code are never mixed into a rerun."""
    import hashlib

    import harness.policies as policies

    h = hashlib.sha256()
    for path in [Path(__file__), *sorted(Path(policies.__file__).parent.glob("*.py"))]:
        h.update(path.name.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def study_storage(folder: Path) -> optuna.storages.BaseStorage:
    """The study's journal file in ``folder`` (shared by every trial, here or on cluster workers)."""
    folder.mkdir(parents=True, exist_ok=True)
    backend = optuna.storages.journal.JournalFileBackend(str(folder / "study.journal"))
    return optuna.storages.JournalStorage(backend)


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


def search(spec: Study, folder: Path, name: str, client: Any = None) -> optuna.Study:
    """Trials until the budget (or ``spec.trials``) is spent; on ``client`` (Dask), as many at once
    as it has workers. Returns the study (its journal stays in ``folder``, so a rerun continues it)."""
    study = make_study(spec, folder, name)
    start = time.monotonic()
    scored = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    done = lambda: len([t for t in study.trials if t.state in scored])  # noqa: E731
    while time.monotonic() - start < spec.budget_s and (spec.trials is None or done() < spec.trials):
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
    if trial.value is None:
        return f"trial {trial.number}: {trial.state.name.lower()}{best_text}"
    e, gap = trial.user_attrs.get("max_e_N", math.nan), trial.user_attrs.get("bellman_gap", math.nan)
    return (
        f"trial {trial.number}: {trial.state.name.lower()}, score {trial.value:.2f} (max e_N {e:.2%}, "
        f"Bellman gap {gap:.2%}; <= 1 passes both){best_text}"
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
    train = {**family_options(spec.family, spec.problem.N_max), **best.user_attrs["options"]}
    found = {
        "score": round(best.value, 6),
        "max_e_N": round(best.user_attrs["max_e_N"], 6),
        "bellman_gap": round(best.user_attrs["bellman_gap"], 6),
        "error_from": spec.error_from,
        "trial": best.number,
        "trials": len(states),
        "pruned": states.count(optuna.trial.TrialState.PRUNED),
        "budget_s": round(spec.budget_s),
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
