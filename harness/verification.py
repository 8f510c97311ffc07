"""Verification as a library: ``harness.verify(policy, dataset=..., checks=...) -> Report``.

Is a policy a faithful and safe approximation of N-step MPC, for every N? Every input is
resolved and validated first (:class:`~harness.checks.base.VerifyError`, nothing has run),
then the checks run in report order, and ``report.json``/``report.md`` are written before the
first and rewritten after each one, so a later failure loses nothing. A check whose gate judged no
row has the verdict ``vacuous`` (:func:`harness.checks.base.settle`): the run does not pass. One
whose gate is off is ``reported`` (reported, not gated): neither a pass nor a failure, so the run
passes when every gated check passed, but not when no check was gated.
``harness verify`` only parses its options into this.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from harness.checks import Check, Context, Section, VerifyError, all_thresholds, resolve_checks
from harness.checks.base import finish
from harness.checks.bounds import BOUND_TOL
from harness.checks.monitor import BoundsMonitor
from harness.dataset.build import MAX_HORIZON
from harness.errors import HarnessError
from harness.io import strict_json, writable_dir
from harness.mpc_cache import ClosedLoopCache, default_root
from harness.parallel import InlineExecutor, executor
from harness.problems import Problem, get_problem
from harness.ranges import MAX_VALUES, parse_int_list
from harness.report import SCHEMA, header, write_report

#: the most closed-loop steps or initial states a run takes (checked before anything is allocated)
MAX_RUN = 1_000_000
#: the most states one closed-loop check holds, cycle counts x initial states x (steps + 1) x n_x
#: (float64: 400 MB for the policy's, as much for MPC's), refused before anything runs
MAX_CLOSED_LOOP_VALUES = 50_000_000


@dataclasses.dataclass(frozen=True)
class Settings:
    """What a verify run does besides its thresholds; the CLI's defaults are these."""

    #: which solver's rows of the dataset to compare with (default: its first)
    solver: str | None = None
    #: used when no dataset is given
    problem: str = "vehicle"
    horizons: list[int] | None = None
    cycles: list[int] | None = None
    samples: int | None = None
    initial_states: int = 50
    initial_states_file: str | Path | None = None
    seed: int = 1
    #: closed-loop r(t); None: the problem's ``closed_loop_reference``
    reference: str | None = None
    steps: int = 200
    plants: tuple[str, ...] = ()
    mpc_solver: str = "ipopt"
    mpc_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    #: where exact-MPC closed loops are kept and reused (:mod:`harness.mpc_cache`):
    #: True the default root (``$RMPC_HARNESS_CACHE``, else the platform's user cache dir:
    #: ``$XDG_CACHE_HOME/rmpc-harness`` on Linux), a path, or
    #: False to solve every closed loop and keep none
    mpc_cache: bool | str | Path = True
    workers: int | None = None
    scheduler: str | None = None
    budget_ms: float | None = None
    budget_profiles: tuple[str, ...] | None = None
    threads: int = 1
    progress: bool = True
    #: a requested certificate P(error > eps) <= mu at confidence 1 - delta (:class:`harness.stats.Guarantee`,
    #: or its text ``eps=...,mu=...,delta=...``): each section that applies says whether its samples suffice
    guarantee: Any = None


#: names a threshold may not take: the settings and :func:`verify`'s own arguments
RESERVED = frozenset(
    {f.name for f in dataclasses.fields(Settings)} | {"policy", "dataset", "checks", "out", "thresholds"}
)


@dataclasses.dataclass
class Report:
    """A verify run's result; :meth:`as_dict` is ``report.json`` (``docs/report-schema.md``)."""

    header: dict[str, Any]
    options: dict[str, Any]
    thresholds: dict[str, Any]
    planned: list[str]
    sections: dict[str, Section] = dataclasses.field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return list(self.sections) == self.planned

    @property
    def passed(self) -> bool:
        """Every gated check passed: all planned checks ran, each passed or is reported, not gated, and
        at least one passed (an incomplete report never passes, nor one with a check that checked
        nothing, nor one whose every check was only reported)."""
        return self.verdict == "pass"

    @property
    def verdict(self) -> str:
        """``pass``; ``fail`` (a check failed); ``incomplete`` (not every check ran, none failed);
        ``vacuous`` (all ran, none failed, but at least one checked nothing); ``reported`` (all ran,
        none failed or checked nothing, but none was gated: every one is reported, not gated)."""
        verdicts = {s.verdict for s in self.sections.values()}
        if "fail" in verdicts:
            return "fail"
        if not self.complete:
            return "incomplete"
        if "vacuous" in verdicts:
            return "vacuous"
        return "pass" if "pass" in verdicts else "reported"

    def as_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "passed": self.passed,
            "verdict": self.verdict,
            "complete": self.complete,
            "header": self.header,
            "options": self.options,
            "thresholds": self.thresholds,
            "checks": {name: s.as_dict() for name, s in self.sections.items()},
        }


def read_initial_states(path: Path, problem: Problem) -> np.ndarray:
    """``{"x0": [...]}`` per line -> ``(K, n_x)``; any bad line is an error naming it."""
    from harness.dataset import read_points

    try:
        return read_points(path, problem, 0, need_ref=False).x0
    except HarnessError as err:
        raise VerifyError(str(err)) from None


def _subset(data: Any, samples: int | None) -> Any:
    """The first ``samples`` samples of a dataset (all when ``None``)."""
    if samples is None:
        return data
    if samples < 1:
        raise VerifyError(f"--samples must be >= 1, got {samples}")
    cut = slice(0, samples)
    per_n = {key: {n: v[cut] for n, v in getattr(data, key).items()} for key in ("u", "x", "cost", "success")}
    return dataclasses.replace(
        data, sample_id=data.sample_id[cut], x0=data.x0[cut], ref=data.ref[cut], **per_n
    )


def _thresholds(checks: list[Check], given: Mapping[str, Any] | None) -> dict[str, Any]:
    """Every threshold of the built-ins and the planned checks: given values parsed (each against its
    declared range), the rest default. A threshold may not take a setting's name (``steps``): it
    would replace that option."""
    known = {**all_thresholds(None), **all_thresholds(checks)}
    taken = sorted(set(known) & RESERVED)
    if taken:
        raise VerifyError(f"threshold(s) {', '.join(taken)} take the name of a verify setting; rename them")
    unknown = sorted(set(given or {}) - set(known))
    if unknown:
        raise VerifyError(f"unknown threshold(s) {', '.join(unknown)}; known: {', '.join(known)}")
    return {name: t.parse((given or {}).get(name, t.default)) for name, t in known.items()}


def _load_data(dataset: Any, settings: Settings) -> Any:
    if dataset is None:
        return None
    if isinstance(dataset, (str, Path)):
        from harness.dataset import load_dataset

        dataset = load_dataset(dataset, settings.solver, problem=settings.problem)
    return _subset(dataset, settings.samples)


def _guarantee(value: Any) -> Any:
    """``Settings.guarantee`` as a validated :class:`~harness.stats.Guarantee` (None stays None)."""
    from harness.stats import Guarantee

    if value is None or isinstance(value, Guarantee):
        return value
    if isinstance(value, str):
        return Guarantee.parse(value)
    if isinstance(value, Mapping):
        return Guarantee.parse(",".join(f"{k}={v}" for k, v in value.items()))
    raise VerifyError(f"guarantee must be 'eps=...,mu=...,delta=...', got {value!r}")


def _int_list(value: Any, what: str) -> list[int] | None:
    """Horizons or cycle counts as text (``1-15``) or integers, each in 1..MAX_HORIZON (an exact
    policy answers for a million cycles; an MPC of that horizon is no test)."""
    if value is None:
        return None
    if isinstance(value, str):
        values = parse_int_list(value, what)
    else:
        values = list(value) if isinstance(value, (list, tuple, range, set, np.ndarray)) else [value]
        ints = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in values)
        if not ints or len(values) > MAX_VALUES or any(v < 1 for v in values):
            raise VerifyError(f"{what} must be at most {MAX_VALUES} integers >= 1, got {value!r}")
        values = sorted({int(v) for v in values})
    if values and values[-1] > MAX_HORIZON:
        raise VerifyError(f"{what} must be in 1..{MAX_HORIZON}, got {values[-1]}")
    return values


def plan(
    policy: Any,
    dataset: Any,
    checks: str | Sequence[str | Check],
    out: Path,
    thresholds: Mapping[str, Any] | None,
    settings: Settings,
) -> tuple[Context, list[Check]]:
    """Resolve and validate every input; raises :class:`VerifyError` (nothing has run yet)."""
    from harness.plants import default_plants, parse_plant
    from harness.policies import load_policy
    from harness.sampling import make_sampler, parse_reference

    s = settings
    writable_dir(Path(out), "--out")
    wanted = resolve_checks(checks)
    names = [c.name for c in wanted]
    needs = set().union(*(c.needs for c in wanted))
    limits = _thresholds(wanted, thresholds)
    try:
        data = _load_data(dataset, s)
        if data is None and "dataset" in needs:
            need = sorted(c.name for c in wanted if "dataset" in c.needs)
            raise VerifyError(f"checks {', '.join(need)} need --dataset PATH")
        problem = data.problem if data is not None else get_problem(s.problem)
        pol = load_policy(policy, problem) if isinstance(policy, str) else policy
        if pol.problem.spec != problem.spec:
            where = f"dataset {data.path}" if data is not None else "--problem"
            raise VerifyError(
                f"policy {pol.name!r} is for problem {pol.problem.spec} but {where} is for {problem.spec}"
            )
        horizons = _int_list(s.horizons, "--horizons") or (data.horizons if data is not None else [])
        if data is not None:
            missing = sorted(set(horizons) - set(data.horizons))
            if missing:
                raise VerifyError(f"dataset has no horizon(s) {missing}; it holds {data.horizons}")
        n_max = max(data.horizons) if data is not None else problem.N_max
        cycles = _int_list(s.cycles, "--cycles") or list(range(1, n_max + 1))
        asked = max([*horizons, *cycles] if "closed_loop" in needs else horizons or cycles)
        if asked > pol.max_cycles:
            raise VerifyError(f"policy {pol.name} answers for at most {pol.max_cycles} cycles, asked {asked}")
        if min(s.steps, s.initial_states, s.threads) < 1 or (s.workers is not None and s.workers < 1):
            raise VerifyError("--steps, --initial-states, --threads and --workers must be >= 1")
        if max(s.steps, s.initial_states) > MAX_RUN:
            raise VerifyError(f"--steps and --initial-states must be <= {MAX_RUN}")
        x0 = read_initial_states(Path(s.initial_states_file), problem) if s.initial_states_file else None
        states = len(x0) if x0 is not None else s.initial_states
        held = len(cycles) * states * (s.steps + 1) * problem.n_x
        if "closed_loop" in needs and held > MAX_CLOSED_LOOP_VALUES:
            raise VerifyError(
                f"the closed loops would hold {held:.3g} state values (cycle counts x initial states x "
                f"(steps + 1) x n_x), more than {MAX_CLOSED_LOOP_VALUES:.0e}: use fewer --cycles, "
                "--initial-states or --steps"
            )
        # the seed also seeds the bootstrap intervals: checked even when the states come from a file
        sampled, _ = make_sampler(problem, n_ref=1).sample(s.seed, range(0 if x0 is not None else states))
        x0 = sampled if x0 is None else x0
        reference, _ = parse_reference(s.reference or problem.closed_loop_reference, problem.n_r)
        plants = list(s.plants) or (default_plants(problem) if "plant" in names else [])
        for spec in plants:
            parse_plant(spec, problem)
    except VerifyError:
        raise
    except HarnessError as err:
        raise VerifyError(str(err)) from None
    monitor = BoundsMonitor(pol, limits[BOUND_TOL.name])
    cache_root = default_root() if s.mpc_cache is True else (Path(s.mpc_cache) if s.mpc_cache else None)
    ctx = Context(
        monitor,
        problem,
        data,
        horizons,
        cycles,
        x0,
        reference,
        plants,
        limits,
        s,
        Path(out),
        InlineExecutor(),
        names,
        mpc_cache=ClosedLoopCache(cache_root),
        reference_text=s.reference or problem.closed_loop_reference,
    )
    for check in wanted:
        check.validate(ctx)
    return ctx, wanted


def verify(
    policy: Any,
    dataset: Any = None,
    checks: str | Sequence[str | Check] = "all",
    out: str | Path = "reports/verify",
    thresholds: Mapping[str, Any] | None = None,
    on_section: Callable[[str, Section], None] | None = None,
    **settings: Any,
) -> Report:
    """Run ``checks`` on ``policy`` (a spec string or a Policy) and write the report under ``out``.

    ``dataset`` is a path or loaded :class:`~harness.dataset.DatasetArrays`; ``thresholds`` maps
    threshold names (``max_error``...) to values; ``settings`` are :class:`Settings` fields.
    ``on_section(name, section)`` is called after each check (the CLI prints its table there).
    """
    fields = {f.name for f in dataclasses.fields(Settings)}
    unknown = sorted(set(settings) - fields)
    if unknown:
        raise TypeError(
            f"verify got unknown setting(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}"
        )
    s = Settings(**settings)
    s = dataclasses.replace(s, guarantee=_guarantee(s.guarantee))
    ctx, wanted = plan(policy, dataset, checks, Path(out), thresholds, s)
    if "torch" in sys.modules:  # small torch batches thrash with more threads next to MPC workers
        sys.modules["torch"].set_num_threads(s.threads)
    ctx.out.mkdir(parents=True, exist_ok=True)
    data = ctx.data
    report = Report(
        header=header(
            policy=policy if isinstance(policy, str) else ctx.policy.name,
            dataset=str(data.path) if data is not None else None,
            dataset_hash=data.content_hash if data is not None and data.manifest else None,
            dataset_solver=data.solver if data is not None else None,
            samples=int(data.x0.shape[0]) if data is not None else 0,
            problem=ctx.problem.spec,
        ),
        options={
            "checks": ctx.checks,
            "horizons": ctx.horizons,
            "cycles": ctx.cycles,
            "initial_states": int(ctx.x0.shape[0]),
            "initial_states_file": str(s.initial_states_file) if s.initial_states_file else None,
            "seed": s.seed,
            "reference": s.reference or ctx.problem.closed_loop_reference,
            "steps": s.steps,
            "plants": ctx.plants,
            "mpc_solver": s.mpc_solver,
            "mpc_options": dict(s.mpc_options),
            "mpc_cache": str(ctx.mpc_cache.root) if ctx.mpc_cache.root is not None else None,
            "guarantee": dataclasses.asdict(s.guarantee) if s.guarantee is not None else None,
        },
        thresholds=ctx.thresholds,
        planned=ctx.checks,
    )
    write_report(report.as_dict(), ctx.out)  # an earlier run's report never stands for this one
    needs_pool = any("solver" in c.needs for c in wanted)
    with executor(s.workers, s.scheduler) if needs_pool else nullcontext(InlineExecutor()) as pool:
        ctx.pool = pool
        for check in wanted:
            section = finish(check, ctx)
            try:
                strict_json(section.as_dict())
            except (TypeError, ValueError) as err:
                raise VerifyError(f"check {check.name!r}: its section is not JSON ({err})") from None
            report.sections[check.name] = section
            write_report(report.as_dict(), ctx.out)
            if on_section is not None:
                on_section(check.name, section)
    return report
