"""The contract every verify check implements, built-in or a plugin.

A check is a class with a ``name``, what it ``needs`` from the run, its ``thresholds`` (each
declared once: the CLI options, the report's ``thresholds`` and the reproduce claims read
them from there) and ``run(context) -> Section``, which only computes. ``figures`` and
``describe`` turn a finished section into PNG files and prose, apart from the numbers.

A section that passes although its gate judged no row (every horizon below the gate's first N, a
plugin's empty table...) checked nothing: :func:`settle` gives it the verdict ``vacuous``, which is
not a pass, for every check alike. A section whose gate is off (falsify without
``max_worst_error``) or that has none says why in :attr:`Section.reported`: if nothing it gates
regardless failed, its verdict is ``reported`` ("reported, not gated"), neither a pass nor a failure.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import Executor
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from harness.errors import VerifyError
from harness.mpc_cache import ClosedLoopCache, Runs
from harness.thresholds import Threshold

if TYPE_CHECKING:
    from harness.checks.monitor import BoundsMonitor
    from harness.dataset import DatasetArrays
    from harness.problems import Problem

#: what a check can need: the dataset of exact solutions, closed loops at ``--cycles``, an exact
#: MPC solver (``--mpc-solver``, run on the pool) or a compute budget (``--budget-ms``)
NEEDS = frozenset({"dataset", "closed_loop", "solver", "timing"})


@dataclasses.dataclass
class Section:
    """A check's result: its verdict, the PASS/FAIL table rows and its own details (JSON-able)."""

    passed: bool
    summary: list[dict[str, Any]]
    details: dict[str, Any] = dataclasses.field(default_factory=dict)
    description: str = ""
    figures: list[str] = dataclasses.field(default_factory=list)
    #: why the gate judged nothing, set by :func:`settle` (the verdict is then ``vacuous``)
    vacuous: str | None = None
    #: why the section is reported, not gated (its gate is off, or it has none), set by the check: a
    #: section that passed then has the verdict ``reported``, one that failed still fails (:func:`settle`)
    reported: str | None = None

    @property
    def judged_rows(self) -> int:
        """Summary rows with a True/False cell (what the table prints as PASS/FAIL): the rows a gate
        judged. A row that is reported but not gated (N below the gate's first) says None there."""
        return sum(any(isinstance(v, (bool, np.bool_)) for v in row.values()) for row in self.summary)

    @property
    def verdict(self) -> str:
        """``pass``, ``fail``, ``vacuous`` (it passed, but its gate checked nothing: not a pass) or
        ``reported`` (nothing failed, but its gate is off: neither a pass nor a failure)."""
        if self.vacuous is not None:
            return "vacuous"
        if self.reported is not None:
            return "reported"
        return "pass" if self.passed else "fail"

    def as_dict(self) -> dict[str, Any]:
        """The report.json section: ``passed``, ``verdict`` (and ``vacuous`` or ``reported``, why, when
        it checked nothing or gated nothing), ``description``, the details, ``summary``, ``figures``."""
        why = {key: value for key in ("vacuous", "reported") if (value := getattr(self, key)) is not None}
        return {
            "passed": bool(self.passed),
            "verdict": self.verdict,
            **why,
            "description": self.description,
            **{k: _plain(v) for k, v in self.details.items()},
            "summary": self.summary,
            "figures": self.figures,
        }


def _plain(value: Any) -> Any:
    """Sections nested in details (one per plant) become their dicts too."""
    if isinstance(value, Section):
        return value.as_dict()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


@dataclasses.dataclass
class Context:
    """Everything a check may use, validated before the first check runs."""

    policy: BoundsMonitor
    problem: Problem
    data: DatasetArrays | None
    horizons: list[int]
    cycles: list[int]
    x0: np.ndarray
    reference: Any
    plants: list[str]
    thresholds: dict[str, Any]
    settings: Any  # harness.verification.Settings
    out: Path
    pool: Executor
    checks: list[str]
    #: exact-MPC closed loops of this run from ``x0``, ``(plant spec, c) -> Runs``: each is solved (or
    #: loaded from :attr:`mpc_cache`) once per run, whichever check asks first
    #: (:func:`harness.checks.closed_loop.mpc_loops`)
    mpc_closed_loops: dict[tuple[str, int], Runs] = dataclasses.field(default_factory=dict)
    #: the persistent store of exact-MPC closed loops (a root of None keeps nothing)
    mpc_cache: ClosedLoopCache = dataclasses.field(default_factory=lambda: ClosedLoopCache(None))
    #: the closed-loop reference as text (part of the cache key)
    reference_text: str = ""

    @property
    def progress(self) -> bool:
        return bool(self.settings.progress)

    @property
    def dataset_sampler(self) -> dict[str, Any] | None:
        """The sampler spec the dataset's points were drawn with (its manifest's ``spec.sampler``);
        None without a dataset or for one built from a points file."""
        manifest = (self.data.manifest or {}) if self.data is not None else {}
        spec = manifest.get("spec")
        sampler = spec.get("sampler") if isinstance(spec, dict) else None
        return sampler if isinstance(sampler, dict) else None


class Check:
    """Base class of a check; subclasses set the class attributes and implement :meth:`run`."""

    name: ClassVar[str]
    needs: ClassVar[frozenset[str]] = frozenset()
    thresholds: ClassVar[tuple[Threshold, ...]] = ()
    #: run by ``--checks all``
    in_all: ClassVar[bool] = False

    def validate(self, ctx: Context) -> None:
        """Refuse unusable inputs (raise :class:`VerifyError`) before any check runs."""

    def run(self, ctx: Context) -> Section:
        raise NotImplementedError

    def figures(self, section: Section, ctx: Context) -> list[str]:
        """PNG files written under ``ctx.out`` for a finished section (names relative to it)."""
        return []

    def describe(self, section: Section, ctx: Context) -> str:
        """What was measured and how it is gated, for the report."""
        return ""

    def nothing_checked(self, section: Section, ctx: Context) -> str:
        """Why a passing ``section`` judged no row, in this check's words (its gate and the run's options)."""
        return f"none of its {len(section.summary)} summary row(s) has a PASS/FAIL verdict"


def _judge(check: Check, section: Section, ctx: Context) -> None:
    """The verdict of a section as :meth:`Check.run` returned it: a failure fails, gated or not (a
    reported section's non-finite output); a pass of a section reported, not gated, is no pass
    (``reported``); a pass whose gate judged no row is none either (``vacuous``)."""
    if not section.passed:
        section.reported = None
    elif section.reported is not None:
        section.passed = False
    elif section.judged_rows == 0:
        section.passed, section.vacuous = False, check.nothing_checked(section, ctx)


def settle(check: Check, section: Any, ctx: Context) -> Section:
    """``section`` as the report keeps it (called once, on what ``run`` returned): it must be a
    :class:`Section` of the documented types (:class:`VerifyError` otherwise: a plugin returning
    None); then :func:`_judge` gives it and each section nested in its details (one per plant) its
    verdict: a pass that judged no row is ``vacuous``, one reported, not gated, is ``reported``."""
    what = f"check {check.name!r}: run() returned"
    if not isinstance(section, Section):
        raise VerifyError(f"{what} {type(section).__name__}, not a harness.checks.base.Section")
    if not isinstance(section.passed, (bool, np.bool_)):
        raise VerifyError(f"{what} a Section whose passed is {type(section.passed).__name__}, not a bool")
    if not (isinstance(section.summary, list) and all(isinstance(row, dict) for row in section.summary)):
        raise VerifyError(f"{what} a Section whose summary is not a list of dicts (one per table row)")
    if not isinstance(section.details, dict):
        raise VerifyError(f"{what} a Section whose details are {type(section.details).__name__}, not a dict")
    if section.reported is not None and not isinstance(section.reported, str):
        raise VerifyError(f"{what} a Section whose reported is {type(section.reported).__name__}, not text")
    section.passed = bool(section.passed)
    _judge(check, section, ctx)
    for value in section.details.values():
        for sub in value.values() if isinstance(value, dict) else [value]:
            if isinstance(sub, Section):
                _judge(check, sub, ctx)
    return section


def finish(check: Check, ctx: Context) -> Section:
    """Run ``check`` and complete its section: :func:`settle`, then its figures (a list of file names)
    and description (text), each refused with :class:`VerifyError` when of another type."""
    section = settle(check, check.run(ctx), ctx)
    figures = check.figures(section, ctx)
    if not (isinstance(figures, list) and all(isinstance(f, str) for f in figures)):
        raise VerifyError(f"check {check.name!r}: figures() returned {figures!r:.80}, not a list of names")
    description = check.describe(section, ctx)
    if not isinstance(description, str):
        raise VerifyError(f"check {check.name!r}: describe() returned {type(description).__name__}, not text")
    section.figures, section.description = figures, description
    return section
