"""Bellman consistency of a policy, through its shrinking-horizon rollout.

For each sample and N the policy drives ``x0`` with ``u_{i-1} = pi^{N-i+1}(x_{i-1}, r_{i:N})``,
i = 1..N (:func:`harness.simulation.shrinking_horizon_rollout`): the sequence an optimal
recurrent policy produces if it learned the principle of optimality. Its cost
``V(x0, r, N; theta)`` is compared with the stored optimum ``V*`` and the controls with the
stored optimal sequence ``u^N_{i-1}*``. A fixed-horizon network answers every ``N-i+1`` with
the same map, so both gaps grow away from its own horizon.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from harness.checks.base import Check, Context, Section, Threshold
from harness.progress import bar
from harness.report import plot_series
from harness.simulation import shrinking_horizon_rollout
from harness.stats import bootstrap_ci, interval_text

MAX_COST_GAP = Threshold("max_cost_gap", 0.05, "Largest mean V/V* - 1.", low=0)


def _stat(values: np.ndarray, fn) -> float:
    return float(fn(values)) if values.size else float("nan")


def rollout_gaps(
    policy: Any, data: Any, problem: Any, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The policy's shrinking-horizon controls ``u (S, n, n_u)`` from the dataset's points, which rows
    have a usable ``V*`` (solved, finite, positive), which rollouts are finite, and the usable rows'
    gaps ``V/V* - 1``: the one definition of the Bellman gap (the check's, and the recipe search's)."""
    u = shrinking_horizon_rollout(policy, data.x0, data.ref, n)
    with np.errstate(all="ignore"):
        v = problem.cost(data.x0, u, data.ref[:, :n])
    v_star = data.cost[n]
    usable = data.success[n] & np.isfinite(v_star) & (v_star > 0)
    finite = np.all(np.isfinite(u), axis=(1, 2)) & np.isfinite(v)
    return u, usable, finite, v[usable] / v_star[usable] - 1.0


class BellmanCheck(Check):
    name = "bellman"
    needs = frozenset({"dataset"})
    thresholds = (MAX_COST_GAP,)
    in_all = True

    def run(self, ctx: Context) -> Section:
        """Cost gap ``V/V* - 1`` and sequence error per N; passes when every mean gap <= the gate."""
        max_cost_gap, data, problem, rows = ctx.thresholds["max_cost_gap"], ctx.data, ctx.problem, []
        for n in bar(ctx.horizons, desc="bellman (policy rollouts)", unit="N", progress=ctx.progress):
            u, usable, finite, gap = rollout_gaps(ctx.policy, data, problem, n)
            seq = np.abs(u - data.u[n]).max(axis=(1, 2))[usable]
            ci = bootstrap_ci(gap)
            mean, lo, hi = ci["estimate"], *(math.nan if b is None else b for b in (ci["low"], ci["high"]))
            ok = bool(gap.size and np.all(finite[usable]) and mean <= max_cost_gap)
            rows.append(
                {
                    "N": n,
                    "cost_gap_mean": mean,
                    "cost_gap_ci_low": lo,
                    "cost_gap_ci_high": hi,
                    "cost_gap_95ci": interval_text(ci),
                    "cost_gap_max": _stat(gap, np.max),
                    "cost_gap_min": _stat(gap, np.min),
                    "sequence_error_max": _stat(seq, np.max),
                    "sequence_error_mean": _stat(seq, np.mean),
                    "samples": int(gap.size),
                    "excluded": int(np.sum(~usable)),
                    "nonfinite_rollouts": int(np.sum(usable & ~finite)),
                    "passed": ok,
                }
            )
        keys = ("N", "cost_gap_mean", "cost_gap_95ci", "cost_gap_max", "sequence_error_max", "samples")
        keys = (*keys, "passed")
        return Section(
            passed=all(r["passed"] for r in rows),
            summary=[{k: r[k] for k in keys} for r in rows],
            details={"max_cost_gap": max_cost_gap, "horizons": rows},
        )

    def figures(self, section: Section, ctx: Context) -> list[str]:
        rows = section.details["horizons"]
        ns = [r["N"] for r in rows]
        gap = {
            "label": f"V/V* - 1 ({ctx.policy.name})",
            "y": [r["cost_gap_mean"] for r in rows],
            "lo": [r["cost_gap_ci_low"] for r in rows],
            "hi": [r["cost_gap_ci_high"] for r in rows],
        }
        sequence = [
            {"label": "max |u - u*|", "y": [r["sequence_error_max"] for r in rows]},
            {"label": "mean over samples of max_i |u - u*|", "y": [r["sequence_error_mean"] for r in rows]},
        ]
        return [
            plot_series(
                ctx.out / "bellman_cost_gap.png", ns, [gap], "horizon N", "cost gap",
                "Shrinking-horizon rollout: cost gap with 95% CI",
                threshold=section.details["max_cost_gap"], logy=True,
            ),
            plot_series(
                ctx.out / "bellman_sequence_error.png", ns, sequence, "horizon N", "sequence error",
                "Shrinking-horizon rollout against the optimal sequence", logy=True,
            ),
        ]  # fmt: skip

    def describe(self, section: Section, ctx: Context) -> str:
        return (
            "Rollout u_{i-1} = pi^{N-i+1}(x_{i-1}, r_{i:N}) from x0; cost gap V/V* - 1 (mean must be <= "
            f"{section.details['max_cost_gap']:g} for every N) and sequence error max_i |u_{{i-1}} - "
            "u^N_{i-1}*| against the stored optimum (reported, not gated). Samples with failed or "
            "zero-cost optima are excluded."
        )
