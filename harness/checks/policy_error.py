"""The paper's policy error ``e_N`` per horizon, with a 95% CI, its tail, a relative error and a
probabilistic certificate.

``e_N`` is the mean over samples of ``|u0*^N - pi^N| / (u*_max - u*_min)``, the range taken over
all samples and horizons of the dataset (:func:`harness.metrics.control_range`). Samples whose
exact solve failed are excluded and counted; a non-finite policy output fails its horizon.
Reported beside it, not gated: the p95/p99/max of that normalised error, the relative error
``|u0* - pi| / max(|u0*|, REL_FLOOR * range)``, and the share of samples with error > ``error_eps``
with its Clopper-Pearson upper bound at 1 - ``guarantee_delta`` (:mod:`harness.stats`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from harness.checks.base import Check, Context, Section, Threshold
from harness.metrics import control_range, normalised_errors
from harness.report import plot_series
from harness.stats import (
    GUARANTEE_DELTA,
    bootstrap_ci,
    certificate_text,
    certify,
    exceedance,
    guarantee_description,
    interval_text,
)

MAX_ERROR = Threshold("max_error", 0.02, "Largest allowed e_N.", low=0)
ERROR_FROM = Threshold(
    "error_from_horizon", 5, "e_N is gated for N >= this.", type=int, aliases=("--error-from",), low=1
)
ERROR_EPS = Threshold(
    "error_eps",
    0.01,
    "Certificate tolerance on a sample's normalised error (1 = the control range).",
    low=0,
    exclusive=True,
)
#: the relative error's denominator is at least this share of the control range (|u0*| near 0)
REL_FLOOR = 0.05


def relative_errors(u_star: np.ndarray, u_policy: np.ndarray, span: np.ndarray) -> np.ndarray:
    """Per sample, the mean over controls of ``|u0* - pi| / max(|u0*|, REL_FLOOR * span)``; NaN rows
    (failed solves) dropped."""
    rel = (np.abs(u_star - u_policy) / np.maximum(np.abs(u_star), REL_FLOOR * span)).mean(axis=-1)
    return rel[np.all(np.isfinite(u_star), axis=-1)]


def percentile(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")


class PolicyErrorCheck(Check):
    name = "policy_error"
    needs = frozenset({"dataset"})
    thresholds = (MAX_ERROR, ERROR_FROM, ERROR_EPS, GUARANTEE_DELTA)
    in_all = True

    def run(self, ctx: Context) -> Section:
        """``e_N`` for every N of ``ctx.horizons``; passes when ``e_N <= max_error`` for N >= the gate."""
        max_error, from_horizon = ctx.thresholds["max_error"], ctx.thresholds["error_from_horizon"]
        eps, delta, guarantee = (
            ctx.thresholds["error_eps"],
            ctx.thresholds["guarantee_delta"],
            ctx.settings.guarantee,
        )
        data, horizons = ctx.data, ctx.horizons
        u0_star = data.u0()
        span = control_range(u0_star, ctx.problem.u_max - ctx.problem.u_min)
        u_policy = ctx.policy.controls(data.x0, data.ref[:, : max(horizons)], cycles=list(horizons))
        wanted = {n: u0_star[n] for n in horizons}
        errors = normalised_errors(wanted, u_policy, span)
        rows = []
        for n in horizons:
            solved = np.all(np.isfinite(wanted[n]), axis=-1)
            nonfinite = int(np.sum(solved & ~np.all(np.isfinite(u_policy[:, n - 1]), axis=-1)))
            raw = np.abs(wanted[n] - u_policy[:, n - 1]).max(axis=-1)[solved]
            ci = bootstrap_ci(errors[n])
            e = ci["estimate"]
            rel = relative_errors(wanted[n], u_policy[:, n - 1], span)
            gated = n >= from_horizon
            ok = nonfinite == 0 and errors[n].size > 0 and (not gated or e <= max_error)
            rows.append(
                {
                    "N": n,
                    "e": e,
                    "ci_low": ci["low"],
                    "ci_high": ci["high"],
                    "ci_method": ci["method"],
                    "e_p95": percentile(errors[n], 95),
                    "e_p99": percentile(errors[n], 99),
                    "e_max": percentile(errors[n], 100),
                    "rel_error_mean": float(rel.mean()) if rel.size else float("nan"),
                    "rel_error_p95": percentile(rel, 95),
                    "exceedance": exceedance(errors[n], eps, delta),
                    "guarantee": certify(errors[n], guarantee) if guarantee is not None else None,
                    "abs_error_max": float(np.max(raw)) if raw.size else float("nan"),
                    "abs_error_p95": float(np.percentile(raw, 95)) if raw.size else float("nan"),
                    "samples": int(errors[n].size),
                    "excluded_failed_solves": int(np.sum(~solved)),
                    "nonfinite_policy_outputs": nonfinite,
                    "threshold": max_error if gated else None,
                    "passed": bool(ok),
                }
            )
        return Section(
            passed=all(r["passed"] for r in rows),
            summary=[summary_row(r) for r in rows],
            details={
                "control_range": span.tolist(),
                "max_error": max_error,
                "from_horizon": from_horizon,
                "error_eps": eps,
                "guarantee_delta": delta,
                "rel_floor": REL_FLOOR,
                "guarantee": dataclasses.asdict(guarantee) if guarantee is not None else None,
                "horizons": rows,
            },
        )

    def nothing_checked(self, section: Section, ctx: Context) -> str:
        d = section.details
        return (
            f"e_N is gated for N >= {d['from_horizon']} (error_from_horizon) and this run's horizons are "
            f"{', '.join(str(r['N']) for r in d['horizons'])}; lower --error-from-horizon or add horizons"
        )

    def figures(self, section: Section, ctx: Context) -> list[str]:
        rows = section.details["horizons"]
        series = {
            "label": f"e_N ({ctx.policy.name})",
            "y": [r["e"] for r in rows],
            "lo": np.array([r["ci_low"] for r in rows], dtype=float),  # None (no interval) -> NaN
            "hi": np.array([r["ci_high"] for r in rows], dtype=float),
        }
        return [
            plot_series(
                ctx.out / "policy_error.png",
                [r["N"] for r in rows],
                [series],
                "horizon N",
                "policy error e_N",
                "Policy error with 95% CI",
                threshold=section.details["max_error"],
                logy=True,
            )  # fmt: skip
        ]

    def describe(self, section: Section, ctx: Context) -> str:
        d = section.details
        return (
            f"e_N = mean |u0*^N - pi^N| / (u*_max - u*_min) with u*_max - u*_min = {d['control_range']} over "
            f"all samples and horizons; threshold e_N <= {d['max_error']:g} for N >= {d['from_horizon']}; "
            f"e_95ci: BCa bootstrap interval of the mean (n samples; fallbacks named); e_p95/e_p99/e_max: "
            f"tail of the per-sample normalised error; rel_mean/rel_p95: |u0* - pi| / max(|u0*|, "
            f"{d['rel_floor']:g} x range); P(e>{d['error_eps']:g}): share of samples with normalised error > "
            f"error_eps = {d['error_eps']:g} and its one-sided Clopper-Pearson upper bound at confidence "
            f"{1 - d['guarantee_delta']:g} (i.i.d. samples), reported, not gated; abs_error_* unnormalised."
            + guarantee_description(d["guarantee"])
        )


def summary_row(r: dict) -> dict:
    """The table row of one horizon: every interval with its n, the tail, relative error, certificate;
    ``passed`` None ("-") for a horizon below the gate that passed (reported, not gated)."""
    ex = r["exceedance"]
    row = {
        "N": r["N"],
        "e": r["e"],
        "e_95ci": interval_text(
            {"low": r["ci_low"], "high": r["ci_high"], "n": r["samples"], "method": r["ci_method"]}
        ),
        "e_p95": r["e_p95"],
        "e_p99": r["e_p99"],
        "e_max": r["e_max"],
        "rel_mean": r["rel_error_mean"],
        "rel_p95": r["rel_error_p95"],
        f"P(e>{ex['eps']:g})": f"{ex['share']:.3g} (ub {ex['upper']:.3g}, n={ex['n']})",
        "abs_error_max": r["abs_error_max"],
    }
    if r["guarantee"] is not None:
        row["guarantee"] = certificate_text(r["guarantee"])
    return {**row, "passed": None if r["threshold"] is None and r["passed"] else r["passed"]}
