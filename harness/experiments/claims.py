"""The paper's claims, each judged by one definition.

``harness reproduce``'s claims table and the suite's leaderboard both call these functions, with the
gates the verify run declared (:func:`limits`), so a claim cannot be held in one report and not held
in the other on the same numbers. Each returns a :class:`Claim`: what the paper says, what was
measured, and ``held`` (None: not measured).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from harness.checks.closed_loop import MAX_COST_RATIO, within_gate
from harness.checks.policy_error import ERROR_FROM, MAX_ERROR
from harness.timing.report import rti_claim_text

#: the paper's speed claim: RMPC over this many times faster than ipopt
SPEED_CLAIM = 5.0
#: the paper's training claim is made after this many iterations
CLAIM_ITERATIONS = 10_000
#: fewer cycle counts than this say nothing about a trend in c
MIN_CYCLE_COUNTS = 3


@dataclass(frozen=True)
class Claim:
    """One claim judged: ``measured`` in full, ``short`` for a table cell, ``held`` None when nothing
    was measured; ``verdict`` overrides the held/not held word (a training run too short to judge)."""

    claim: str
    held: bool | None
    measured: str
    short: str = ""
    override: str | None = None

    @property
    def verdict(self) -> str:
        if self.override is not None:
            return self.override
        return "not measured" if self.held is None else ("held" if self.held else "not held")

    def row(self) -> dict[str, str]:
        """A row of reproduce's claims table."""
        return {"claim": self.claim, "measured": self.measured, "verdict": self.verdict}

    def cell(self) -> str:
        """A leaderboard cell: ``held (0.35%)``, or ``not measured``."""
        return self.verdict if self.held is None else f"{self.verdict} ({self.short or self.measured})"


def limits(verify: dict[str, Any]) -> tuple[float, int, float]:
    """The verify run's own e_N gate, its first gated N and its L-ratio gate (the checks' defaults when
    the report has none): claims are judged by the thresholds the checks declare."""
    given = verify.get("thresholds", {}) if isinstance(verify, dict) else {}
    return tuple(given.get(t.name, t.default) for t in (MAX_ERROR, ERROR_FROM, MAX_COST_RATIO))


def _pct(v: float | None) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.2%}"


def error_claim_text(max_error: float, n_from: int) -> str:
    return f"e_N < {max_error:.0%} for all N >= {n_from}"


def policy_error(per_n: dict[int, float], max_error: float, n_from: int, subject: str) -> Claim:
    """e_N under the gate at every gated N (the verified policy's e_N per N)."""
    claim = f"{error_claim_text(max_error, n_from)} ({subject})"
    gated = {n: e for n, e in per_n.items() if n >= n_from and e is not None and math.isfinite(e)}
    if not gated:
        return Claim(claim, None, f"no e_N at N >= {n_from}")
    worst = max(gated, key=lambda n: gated[n])
    below = [n for n in sorted(per_n) if n < n_from]
    measured = f"max e_N (N>={n_from}) = {gated[worst]:.2%} at N={worst}"
    if below:
        measured += f"; e_1..e_{n_from - 1} = " + ", ".join(_pct(per_n[n]) for n in below)
    return Claim(claim, gated[worst] < max_error, measured, _pct(gated[worst]))


def training_error(curves: dict[str, Any], max_error: float, n_from: int) -> Claim:
    """The paper's e_N claim on its own training runs after :data:`CLAIM_ITERATIONS` iterations
    (the mean over runs at the last evaluation)."""
    claim = f"{error_claim_text(max_error, n_from)} after 1e4 iterations (paper objective)"
    if not curves:
        return Claim(claim, None, "no evaluation in the paper objective's training log")
    last = {n: c["mean"][-1] for n, c in curves["curves"].items()}
    gated = {n: e for n, e in last.items() if n >= n_from}
    if not gated:
        return Claim(claim, None, f"no e_N at N >= {n_from}")
    worst = max(gated, key=lambda n: gated[n])
    its = curves["iterations"][-1]
    measured = (
        f"max e_N (N>={n_from}) = {gated[worst]:.2%} at N={worst} after {its} iterations "
        f"(mean of {curves['runs']} runs)"
    )
    override = None if its >= CLAIM_ITERATIONS else f"not reached ({its} < 1e4 iterations)"
    return Claim(claim, gated[worst] < max_error, measured, _pct(gated[worst]), override)


#: the paper compares with ipopt, the exact MPC of every harness run unless told otherwise
AS_WELL_AS_MPC = "the learned policy performs as well as ipopt for every horizon (closed-loop L)"


def as_well_as_mpc(deviations: dict[int, float | None], max_ratio: float) -> Claim:
    """``L_policy / L_mpc - 1`` per c, judged two-sided at every c: a policy far cheaper than exact
    c-step MPC does not approximate it either (whatever direction the verify run's ``cost_gate``
    took). A c whose ratio is undefined (L_mpc = 0) is not judged."""
    known = {c: d for c, d in deviations.items() if d is not None and math.isfinite(d)}
    if not known:
        return Claim(AS_WELL_AS_MPC, None, "no closed-loop cost ratio")
    apart = max(known, key=lambda c: abs(known[c]))
    worse = max(known, key=lambda c: known[c])
    outside = [c for c, d in sorted(known.items()) if not within_gate(d, max_ratio, "two-sided")]
    listed = ", ".join(f"c={c} ({known[c]:+.2%})" for c in outside)
    where = f"outside at {listed}" if outside else "inside at every c"
    measured = (
        f"L_policy/L_mpc - 1 (signed, c = {min(known)}..{max(known)}): largest deviation "
        f"{known[apart]:+.2%} at c={apart} (policy {'cheaper' if known[apart] < 0 else 'costlier'}), "
        f"largest excess {known[worse]:+.2%} at c={worse}; two-sided band +-{max_ratio:.0%}: {where}"
    )
    short = f"{known[apart]:+.2%} at c={apart}"
    if outside:
        short += f", {len(outside)} of {len(known)} c outside"
    return Claim(AS_WELL_AS_MPC, not outside, measured, short)


SPEED = f"RMPC over {SPEED_CLAIM:g}x faster than ipopt at N = c"


def speed(speedups: dict[str, float], where: str, extra: str = "") -> Claim:
    """Held when the fastest backend's median is over :data:`SPEED_CLAIM` times faster than ipopt's
    best median at the same N, in the same benchmark run (``speedups``: backend -> ipopt / backend)."""
    known = {k: v for k, v in speedups.items() if v is not None and math.isfinite(v)}
    claim = f"{SPEED} = {where}"
    if not known:
        return Claim(claim, None, "not timed against ipopt in this run")
    best = max(known, key=lambda k: known[k])
    measured = "; ".join(f"{k}: {v:.1f}x" for k, v in known.items()) + extra
    return Claim(claim, known[best] > SPEED_CLAIM, measured, f"{known[best]:.1f}x, {best}")


FASTER_THAN_RTI = "faster than one acados SQP-RTI step"


def faster_than_rti(speedup: float | None, backend: str) -> Claim:
    """Batch-1 latency below one RTI step of the same problem in the same benchmark run."""
    if speedup is None or not math.isfinite(speedup):
        return Claim(FASTER_THAN_RTI, None, "no RTI step timed in this run")
    return Claim(FASTER_THAN_RTI, speedup > 1, f"{speedup:.1f}x, {backend}")


RTI = "RMPC (native) against acados SQP-RTI at c = N = 15"


def rti(numbers: dict[str, Any] | None) -> Claim:
    """The closed-loop RTI claim of a bench run, as :func:`harness.timing.report.rti_claim` judges it
    for ``timing.md`` too (the fastest of its RTI timings, named): faster per step, and L at most
    ``MAX_COST_RATIO`` above RTI's."""
    if numbers is None:
        return Claim(RTI, None, "no closed-loop benchmark of both acados-rti and rmpc native in this run")
    return Claim(RTI, bool(numbers["held"]), f"median time per step: {rti_claim_text(numbers)}")


MORE_CYCLES = "more recurrent cycles reduce the closed-loop cost L"


def more_cycles_lower_cost(cost_by_c: dict[int, float]) -> Claim:
    """Held when L falls with c: Spearman rho(c, L) < 0 and L at the largest c below L at the smallest
    (c sorted, whatever order the report lists them in); not measured below :data:`MIN_CYCLE_COUNTS`."""
    by_c = dict(sorted((int(c), v) for c, v in cost_by_c.items() if v is not None and math.isfinite(v)))
    if len(by_c) < MIN_CYCLE_COUNTS:
        return Claim(MORE_CYCLES, None, f"{len(by_c)} cycle count(s): a trend needs {MIN_CYCLE_COUNTS}")
    cs, ls = list(by_c), list(by_c.values())
    rho = float(spearmanr(cs, ls).statistic)
    rises = int(np.sum(np.diff(ls) > 0))
    measured = (
        f"L(c={cs[0]}) = {ls[0]:.4g}, L(c={cs[-1]}) = {ls[-1]:.4g}; Spearman rho(c, L) = {rho:.2f}; "
        f"L rises at {rises} of {len(ls) - 1} steps"
    )
    short = f"Spearman rho(c, L) {rho:.2f}; L {ls[0]:.3g} -> {ls[-1]:.3g}"
    return Claim(MORE_CYCLES, bool(rho < 0 and ls[-1] < ls[0]), measured, short)
