"""The contract every verify check implements, built-in or a plugin.

A check is a class with a ``name``, what it ``needs`` from the run, its ``thresholds`` (each
declared once: the CLI options, the report's ``thresholds`` and the reproduce claims read
them from there) and ``run(context) -> Section``, which only computes. ``figures`` and
``describe`` turn a finished section into PNG files and prose, apart from the numbers.
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import Executor
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from harness.dataset.closed_loops import ClosedLoopCache, Runs
from harness.errors import HarnessError

if TYPE_CHECKING:
    from harness.checks.bounds import BoundsMonitor
    from harness.dataset import DatasetArrays
    from harness.problems import Problem

#: what a check can need: the dataset of exact solutions, closed loops at ``--cycles``, an exact
#: MPC solver (``--mpc-solver``, run on the pool) or a compute budget (``--budget-ms``)
NEEDS = frozenset({"dataset", "closed_loop", "solver", "timing"})


class VerifyError(HarnessError):
    """Bad input to a verify run (unknown check, mismatched problems, bad files...): nothing ran."""


@dataclasses.dataclass(frozen=True)
class Threshold:
    """A gate of a check: one name everywhere (``--max-error``, ``thresholds.max_error``)."""

    name: str
    default: float | int | str
    help: str
    type: type = float
    #: older CLI spellings that still work
    aliases: tuple[str, ...] = ()
    #: a gate that is a named choice (``cost_gate``) rather than a number: the allowed values
    choices: tuple[str, ...] = ()

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def parse(self, value: Any) -> float | int | str:
        if self.choices:
            if value not in self.choices:
                raise VerifyError(
                    f"threshold {self.name} must be one of {', '.join(self.choices)}, got {value!r}"
                )
            return value
        try:
            parsed = self.type(value)
            finite = math.isfinite(parsed) and abs(parsed) < 1e300  # an int of 20 digits is no gate
        except (TypeError, ValueError, OverflowError):
            raise VerifyError(
                f"threshold {self.name} must be a {self.type.__name__}, got {value!r}"
            ) from None
        if not finite:
            raise VerifyError(f"threshold {self.name} must be finite, got {value!r}")
        return parsed


@dataclasses.dataclass
class Section:
    """A check's result: its verdict, the PASS/FAIL table rows and its own details (JSON-able)."""

    passed: bool
    summary: list[dict[str, Any]]
    details: dict[str, Any] = dataclasses.field(default_factory=dict)
    description: str = ""
    figures: list[str] = dataclasses.field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """The report.json section: ``passed``, ``description``, the details, ``summary``, ``figures``."""
        return {
            "passed": bool(self.passed),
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
