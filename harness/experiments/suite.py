"""``harness suite``: every problem of the suite x every learned policy, against exact MPC.

The form is benchopt's: a declared set of problems and policies, each result a recorded
``harness`` command (:mod:`harness.experiments.pipeline`, the machinery ``reproduce`` uses: a stage is reused
only when its command, inputs, code and versions match and it was made here), then one table
per problem and one summary, written from the files alone (:mod:`harness.experiments.leaderboard`).

Per problem: a held-out dataset (ipopt; the policies never train on it, they only report e_N on
it), then per policy a training run under a time limit (the same for every policy: comparable
budgets), a verify against exact MPC, and a latency benchmark of every policy and solver. The
stages run in phases (datasets, training, verification, timing); inside a phase, independent
chains run side by side: training runs two at a time on a 2-core machine (one torch thread
each), verifies of one problem one after the other (the first computes the exact-MPC closed
loops, the others reuse them from the MPC cache), timing alone on a quiet machine. With a Dask
scheduler the datasets and verifies hand their solves to the cluster, and training runs are
cluster tasks; timing always runs here, since it measures this machine.

A run directory is data: the problems its ``run.json`` names load only if they are registered
(:func:`stored_problem`), and ``publish`` ships only the run's own regular files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import subprocess
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harness.experiments.layout import SuiteLayout
from harness.experiments.pipeline import Call, Run, RunError, Stage, StageFailed
from harness.experiments.stages import bench_stage, dataset_stage, parallel, train_stage, verify_stage
from harness.parallel import SchedulerError, connect
from harness.policies.recipes import FAMILIES, Recipe, family_options, load_recipe, recipe_path, shipped
from harness.problems import Problem, get_problem, parse_overrides, problem_from_stored

#: learned policies of the suite: the policy families, name -> ``harness train`` options
POLICIES = FAMILIES
#: the policy kind each trains (the spec verify and bench load it by)
KIND = {name: options["policy"] for name, options in FAMILIES.items()}
#: rows that verify a family's policy behind the safety layer, on problems with path constraints:
#: row name -> the family whose checkpoint it wraps
SAFE_ROWS = {"rmpc-balanced-safe": "rmpc-balanced"}
#: the layer those rows deploy (a prefix of ``LAYERS``): the filter keeps a policy that rides a
#: constraint on its own candidates, where the plain layer fell back on 44-46% of the steps
SAFETY_LAYER = "filter"


def methods(pb: Problem, policies: tuple[str, ...] | list[str]) -> list[str]:
    """The rows of a problem: every policy, and the safety-layer rows where it has constraints."""
    safe = [row for row, base in SAFE_ROWS.items() if base in policies and pb.n_h]
    return [*policies, *safe]


def base_family(method: str) -> str:
    """The family whose training a row shows (a safety row: the policy it wraps)."""
    return SAFE_ROWS.get(method, method)


def policy_spec(method: str, checkpoint: Path) -> str:
    """The spec verify loads a row's policy by: ``KIND:CHECKPOINT``, behind :data:`SAFETY_LAYER`
    for a safety row."""
    base = base_family(method)
    spec = f"{KIND[base]}:{checkpoint}"
    return f"{SAFETY_LAYER}:{spec}" if method in SAFE_ROWS else spec


#: the six standard problems
PROBLEMS = ("vehicle", "double_integrator", "cartpole", "cstr", "chain", "quadrotor")
#: verify's checks for the leaderboard's columns
CHECKS = "policy_error,bellman,closed_loop,constraints,bounds"


@dataclass(frozen=True)
class SuiteProfile:
    name: str
    problems: tuple[str, ...]
    #: held-out samples per problem
    samples: int
    #: per training run: a wall-time cap, and per problem the iterations (the same for every policy
    #: of a problem, and the length of the cosine lr schedule), sized from measured speeds so that
    #: the schedule ends near the cap; "default" for problems not listed
    time_limit: str
    iterations: dict[str, int]
    eval_every: int
    initial_states: int
    steps: int
    #: extra ``harness bench`` arguments of the timing stage
    bench: tuple[str, ...]
    #: chain sizes (masses) whose latency is measured for the latency-against-n_x figure
    chain_sizes: tuple[int, ...]
    expected: str
    #: train each family with its shipped recipe (``harness train --recipe PROBLEM-FAMILY``) where
    #: there is one, its warm start on a training dataset of its own; else the options below
    recipes: bool = False
    #: the wall-time cap of a recipe's training: the trial time ``harness tune`` found it under
    recipe_time_limit: str = "10m"


PROFILES = {
    "quick": SuiteProfile(
        name="quick",
        problems=("double_integrator", "cartpole"),
        samples=16,
        time_limit="8s",
        iterations={"default": 400},
        eval_every=100,
        initial_states=3,
        steps=40,
        bench=("--quick",),
        chain_sizes=(),
        expected="two small problems, about 3 minutes on 2 cores",
    ),
    "tiny": SuiteProfile(
        name="tiny",
        problems=("double_integrator",),
        samples=4,
        time_limit="3s",
        iterations={"default": 20},
        eval_every=10,
        initial_states=2,
        steps=10,
        bench=("--quick",),
        chain_sizes=(),
        expected="one problem, about 2 minutes (100 s measured at load 3-4 on 2 cores)",
    ),
    "full": SuiteProfile(
        name="full",
        problems=PROBLEMS,
        samples=100,
        time_limit="3m",
        # it/s of rmpc at batch 128 on one thread, measured: cstr 2.3, quadrotor 3.7, chain 3.5
        iterations={"default": 3000, "cartpole": 1500, "chain": 600, "quadrotor": 600, "cstr": 400},
        eval_every=250,
        initial_states=10,
        steps=100,
        bench=("--quick",),
        chain_sizes=(3, 4, 5),
        expected="6 problems x 4 policies, <= 3 minutes of training each: about 50 minutes on 2 cores",
        recipes=True,
    ),
}


def stored_problem(spec: Any, source: str) -> Problem:
    """The problem a run record names (a spec string ``name[:key=value,...]``), loaded as
    :func:`~harness.problems.problem_from_stored` loads a stored spec: registered problems only,
    so a data file never chooses code to import. :class:`ProblemError` or :class:`RunError`."""
    if not isinstance(spec, str):
        raise RunError(f"{source}: a problem is {json.dumps(spec)[:40]}, expected a spec string")
    name, _, rest = spec.partition(":")
    if "." in name:
        raise RunError(
            f"{source}: problem {spec!r} is an import path; a suite run records its problems in run.json, "
            "which may name registered problems only (a data file never chooses code to import): "
            "register it in the harness.problems entry point group"
        )
    try:
        params = {k: float(v) for k, v in parse_overrides(rest).items()}
    except ValueError as err:
        problem_from_stored({"name": name}, source=source)  # an unregistered name says so first
        raise RunError(f"{source}: problem {spec!r} is not name[:key=number,...] ({err})") from None
    return problem_from_stored({"name": name, "params": params}, source=source)


def record_problems(record: dict[str, Any], path: Path) -> dict[str, Problem]:
    """Every problem of a run record (``path``, its ``run.json``), by spec; checked before use."""
    return {spec: stored_problem(spec, str(path)) for spec in record.get("problems", [])}


@dataclass
class SuiteStage:
    """A pipeline stage with the suite's bookkeeping: its phase, the stages it needs, its budget."""

    stage: Stage
    phase: str
    needs: tuple[str, ...] = ()
    budget: str = ""
    #: stages this one can do without: name -> the arguments (and input) dropped when it failed, so
    #: one diverged training does not cost its problem the timing of every other policy
    optional: dict[str, list[tuple[list[str], Path]]] = field(default_factory=dict)

    def without(self, failed: dict[str, str]) -> Stage:
        """The stage with the parts of failed optional stages removed."""
        gone = [part for n in self.optional if n in failed for part in self.optional[n]]
        if not gone:
            return self.stage
        args, inputs = list(self.stage.args), list(self.stage.inputs)
        for part, path in gone:
            i = next(i for i in range(len(args)) if args[i : i + len(part)] == part)
            del args[i : i + len(part)]
            if path in inputs:  # a safety row shares its family's checkpoint
                inputs.remove(path)
        return dataclasses.replace(self.stage, args=args, inputs=inputs)


@dataclass
class Plan:
    """The stages of one suite run, by problem."""

    layout: SuiteLayout
    profile: SuiteProfile
    problems: tuple[str, ...]
    policies: tuple[str, ...]
    stages: list[SuiteStage] = field(default_factory=list)

    @property
    def out(self) -> Path:
        return self.layout.out


def train_options(spec: str, pb: Problem, policy: str) -> dict[str, Any]:
    """``harness train`` options of one suite policy on one problem: its kind and objective, the
    small architecture, N_max (the mlp bank: one network per N = 1..N_max)."""
    return {"problem": spec, **family_options(policy, pb.N_max), "arch": "small"}


def shipped_recipe(pb: Problem, family: str) -> Recipe | None:
    """The shipped recipe ``PROBLEM-FAMILY`` (with its name), or None."""
    name = f"{pb.name}-{family}"
    if name not in shipped():
        return None
    return dataclasses.replace(load_recipe(name), source=name)


def imitation_stage(at: SuiteLayout, spec: str, recipe: Recipe, solve: dict[str, Any]) -> SuiteStage:
    """The training dataset a recipe's warm start imitates (never the held-out one)."""
    table = recipe.imitation
    build = dataset_stage(
        at.imitation_stage(spec), at.imitation_dataset(spec), problem=spec, solver="ipopt", **table, **solve
    )
    budget = f"{table.get('samples')} training samples x N = {table.get('horizons', '1-N_max')} (ipopt)"
    return SuiteStage(build, "dataset", budget=budget)


def cycles(pb: Problem) -> list[int]:
    """The cycle counts a suite verify closes the loop at: 1, N_max and three between."""
    n = pb.N_max
    return sorted({1, max(1, n // 4), max(1, n // 2), (3 * n) // 4, n})


def plan(
    p: SuiteProfile,
    out: Path,
    problems: tuple[str, ...] | None = None,
    policies: tuple[str, ...] | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
) -> Plan:
    """Every stage of a profile (restricted to ``problems`` and ``policies`` when given), in order.
    ``out`` is made absolute: a stage's command may run in another folder (bench runs its tests
    from the repository, a Dask worker from its own)."""
    at = SuiteLayout(Path(os.path.abspath(out)))
    result = Plan(at, p, tuple(problems or p.problems), tuple(policies or POLICIES))
    solve = parallel(workers, scheduler)
    # registered problems only, as the record is read back: a run.json never chooses code to import
    loaded = {spec: stored_problem(spec, "--problems") for spec in result.problems}
    for spec in result.problems:
        pb = loaded[spec]
        data = at.dataset(spec)
        build = dataset_stage(
            at.dataset_stage(spec),
            data,
            problem=spec,
            samples=p.samples,
            horizons=f"1-{pb.N_max}",
            solver="ipopt",
            seed=2000,
            **solve,
        )
        budget = f"{p.samples} held-out samples x N = 1..{pb.N_max} (ipopt)"
        result.stages.append(SuiteStage(build, "dataset", budget=budget))
        iterations = p.iterations.get(pb.name, p.iterations["default"])
        for policy in result.policies:
            recipe = shipped_recipe(pb, policy) if p.recipes else None
            common = {
                "time_limit": p.time_limit if recipe is None else p.recipe_time_limit, "threads": 1,
                "eval_dataset": data, "eval_every": p.eval_every, "seed": 0,
            }  # fmt: skip
            needs = (at.dataset_stage(spec),)
            inputs = [data]
            if recipe is None:
                options = {
                    **train_options(spec, pb, policy), "lr": "1e-2", "batch": 128, "lr_schedule": "cosine",
                    "warmup": 100, "iterations": iterations,
                }  # fmt: skip
                budget = f"{iterations} iterations or {p.time_limit}, whichever comes first"
            else:
                options = {"problem": spec, "recipe": recipe.source}
                inputs.append(recipe_path(recipe.source))  # a changed recipe trains again
                if recipe.warm_start:
                    imitation = imitation_stage(at, spec, recipe, solve)
                    same = [s for s in result.stages if s.stage.name == imitation.stage.name]
                    if not same:
                        result.stages.append(imitation)
                    elif same[0].stage.args != imitation.stage.args:  # one training dataset per problem
                        raise RunError(
                            f"the recipes of {pb.name} build different warm-start datasets ([imitation] of "
                            f"{recipe.source} differs from an earlier one); give them the same table"
                        )
                    needs += (imitation.stage.name,)
                    options["imitation_dataset"] = at.imitation_dataset(spec)
                    inputs.append(at.imitation_dataset(spec))
                its = recipe.train.get("iterations", "?")
                cap = p.recipe_time_limit
                budget = f"recipe {recipe.source}: {its} iterations or {cap}, whichever comes first"
            train = train_stage(
                at.train_stage(spec, policy), at.checkpoint(spec, policy), inputs=inputs, **options, **common
            )
            result.stages.append(SuiteStage(train, "train", needs=needs, budget=budget))
        cs = cycles(pb)
        for policy in methods(pb, result.policies):
            ckpt = at.checkpoint(spec, base_family(policy))
            check = verify_stage(
                at.verify_stage(spec, policy),
                at.verify(spec, policy),
                inputs=[ckpt, data],
                policy=policy_spec(policy, ckpt),
                dataset=data,
                checks=CHECKS,
                cycles=",".join(map(str, cs)),
                initial_states=p.initial_states,
                steps=p.steps,
                **solve,
            )
            at_c = ",".join(map(str, cs))
            budget = f"{p.initial_states} initial states x {p.steps} steps at c = {at_c}; MPC ipopt"
            needs = (at.dataset_stage(spec), at.train_stage(spec, base_family(policy)))
            result.stages.append(SuiteStage(check, "verify", needs=needs, budget=budget))
        timed = {policy: at.checkpoint(spec, base_family(policy)) for policy in methods(pb, result.policies)}
        timing = bench_stage(
            at.timing_stage(spec),
            at.timing(spec),
            at.latency(spec),
            [*p.bench, "--problem", spec, "-k", "test_problem_latency"],
            inputs=list(dict.fromkeys(timed.values())),
            policy=[f"{spec}={policy_spec(policy, ckpt)}" for policy, ckpt in timed.items()],
            name="latency",
        )
        # one diverged training does not cost its problem the timing of every other policy
        optional: dict[str, list[tuple[list[str], Path]]] = {}
        for policy, ckpt in timed.items():
            part = (["--policy", f"{spec}={policy_spec(policy, ckpt)}"], ckpt)
            optional.setdefault(at.train_stage(spec, base_family(policy)), []).append(part)
        budget = f"batch-1 latency at c = N = {pb.N_max}: " + " ".join(p.bench)
        result.stages.append(SuiteStage(timing, "timing", budget=budget, optional=optional))
    if p.chain_sizes:
        result.stages += chain_scaling(p, at, result.policies)
    return result


#: the policies timed against the chain's n_x (rmpc-paper has rmpc-balanced's network and speed)
SCALING_POLICIES = ("rmpc-balanced", "stepmlp", "mlp")


def chain_scaling(p: SuiteProfile, at: SuiteLayout, policies: tuple[str, ...]) -> list[SuiteStage]:
    """Latency against n_x on the chain of ``p.chain_sizes`` masses: each policy's network is made by
    a one-iteration ``harness train`` (a latency does not depend on the weights, only on the sizes),
    then one latency benchmark over every size."""
    stages, timed = [], []
    specs = [f"chain:masses={masses}" for masses in p.chain_sizes]
    for spec in specs:
        pb = get_problem(spec)
        for policy in (q for q in SCALING_POLICIES if q in policies):
            ckpt = at.scaling_checkpoint(spec, policy)
            network = train_stage(
                at.scaling_stage(spec, policy),
                ckpt,
                **train_options(spec, pb, policy),
                iterations=1,
                seed=0,
                threads=1,
            )
            budget = "1 iteration: a network of the suite's size, for timing only (not trained)"
            stages.append(SuiteStage(network, "train", budget=budget))
            timed.append((spec, policy, ckpt))
    timing = bench_stage(
        at.SCALING_TIMING,
        at.scaling,
        at.scaling_latency,
        [*p.bench, "-k", "test_problem_latency"],
        inputs=[c for _, _, c in timed],
        owned=at.scaling / "benchmarks",
        problem=specs,
        policy=[f"{spec}={KIND[policy]}:{ckpt}" for spec, policy, ckpt in timed],
        name="latency",
    )
    budget = f"batch-1 latency at c = N = N_max, chains of {', '.join(map(str, p.chain_sizes))} masses"
    stages.append(SuiteStage(timing, "timing", needs=tuple(s.stage.name for s in stages), budget=budget))
    return stages


#: the phases in order, and how many of a phase's chains run at once here (None: one per core)
PHASES: dict[str, int | None] = {"dataset": 1, "train": None, "verify": 1, "timing": 1}


def chains(stages: list[SuiteStage], phase: str) -> list[list[SuiteStage]]:
    """A phase's stages as chains that may run side by side: training runs each alone, the other
    phases one chain per problem (a problem's verifies share its exact-MPC closed loops)."""
    mine = [s for s in stages if s.phase == phase]
    if phase == "train":
        return [[s] for s in mine]
    by_problem: dict[str, list[SuiteStage]] = {}
    for s in mine:
        by_problem.setdefault(s.needs[0] if s.needs else s.stage.name, []).append(s)
    return list(by_problem.values())


#: how long ``suite run --scheduler`` waits for the scheduler before it refuses the address
CONNECT_TIMEOUT = "3s"


@contextmanager
def dask_call(address: str) -> Iterator[Call]:
    """Run a stage's command as a task on the Dask cluster at ``address`` (its exit code back);
    the workers must see this machine's files and Python, as for ``build-dataset --scheduler``.

    An address that cannot be used (no scheme or port, nobody listening within
    :data:`CONNECT_TIMEOUT`) is a one-line :class:`~harness.parallel.SchedulerError`: enter this
    before anything is run or written.
    """
    if not address.strip():
        raise SchedulerError("--scheduler needs an address, e.g. tcp://host:8786")
    client = connect(address, CONNECT_TIMEOUT)

    def call(command: list[str]) -> int:
        return int(client.submit(subprocess.call, list(command), pure=False).result())

    try:
        yield call
    finally:
        client.close()


def execute(
    run: Run,
    the_plan: Plan,
    echo: Callable[[str], None] = print,
    remote: Call | None = None,
    local: Call = subprocess.call,
) -> dict[str, str]:
    """Run the plan phase by phase; a failed stage stops only the stages that need it. ``local``
    runs a command here (tests pass a fake); with ``remote`` (:func:`dask_call`) training runs go
    to the cluster. The problems the run's record already names (earlier parts) are checked
    first, so a record naming an unregistered one is refused before any stage runs.

    Returns the failures: stage name -> why (its exit code, or the failed stage it needed).
    """
    failed: dict[str, str] = {}
    record_problems(run.record, run.path)
    for s in the_plan.stages:  # a linked folder in any stage's way is refused before one runs
        run.owned(s.stage)
    with run.lock:  # a run in parts (--problems) adds to what earlier parts covered
        planned = tuple(s.stage.name for s in the_plan.stages)
        for key, names in (
            ("problems", the_plan.problems),
            ("policies", the_plan.policies),
            ("planned", planned),
        ):
            run.record[key] = list(dict.fromkeys([*run.record.get(key, []), *names]))
        run.record["failed"] = {
            k: v
            for k, v in run.record.get("failed", {}).items()
            if k not in {s.stage.name for s in the_plan.stages}
        }
        run.save()
    _phases(run, the_plan, echo, local, remote, failed)
    with run.lock:
        run.record["failed"].update(failed)
        run.save()
    return failed


def _phases(
    run: Run,
    the_plan: Plan,
    echo: Callable[[str], None],
    local: Call,
    remote: Call | None,
    failed: dict[str, str],
) -> None:
    """:func:`execute`'s loop: each phase's chains side by side, stages of a chain in order."""
    for phase, local_jobs in PHASES.items():
        jobs = local_jobs or os.cpu_count() or 1
        call = local
        if remote is not None and phase == "train":
            jobs, call = len(chains(the_plan.stages, phase)) or 1, remote

        def run_chain(chain: list[SuiteStage], call: Call = call) -> None:
            for s in chain:
                missing = [n for n in s.needs if n in failed]
                if missing:
                    failed[s.stage.name] = f"needs {', '.join(missing)}, which failed"
                    echo(f"[{s.stage.name}] not run: {failed[s.stage.name]}")
                    continue
                try:
                    run.run(s.without(failed), echo=echo, call=call)
                except StageFailed as err:
                    failed[s.stage.name] = str(err)
                    echo(f"[{s.stage.name}] FAILED: {err}")
                with run.lock:
                    run.record["stages"].get(s.stage.name, {})["budget"] = s.budget
                    run.save()

        todo = chains(the_plan.stages, phase)
        with ThreadPoolExecutor(max(1, min(jobs, len(todo) or 1))) as pool:
            list(pool.map(run_chain, todo))


def commands(the_plan: Plan) -> list[str]:
    """The plan's commands, for ``--dry-run``."""
    return [f"[{s.phase}] harness {shlex.join(s.stage.args)}" for s in the_plan.stages]
