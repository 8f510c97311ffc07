"""The paper's policy error ``e_N`` per horizon, with a 95% CI and the raw error tail.

``e_N`` is the mean over samples of ``|u0*^N - pi^N| / (u*_max - u*_min)``, the range taken over
all samples and horizons of the dataset (:func:`harness.metrics.control_range`). Samples whose
exact solve failed are excluded and counted; a non-finite policy output fails its horizon.
"""

from __future__ import annotations

import numpy as np

from harness.checks.base import Check, Context, Section, Threshold
from harness.metrics import control_range, normalised_errors
from harness.report import mean_ci, plot_series

MAX_ERROR = Threshold("max_error", 0.02, "Largest allowed e_N.")
ERROR_FROM = Threshold(
    "error_from_horizon", 5, "e_N is gated for N >= this.", type=int, aliases=("--error-from",)
)


class PolicyErrorCheck(Check):
    name = "policy_error"
    needs = frozenset({"dataset"})
    thresholds = (MAX_ERROR, ERROR_FROM)
    in_all = True

    def run(self, ctx: Context) -> Section:
        """``e_N`` for every N of ``ctx.horizons``; passes when ``e_N <= max_error`` for N >= the gate."""
        max_error, from_horizon = ctx.thresholds["max_error"], ctx.thresholds["error_from_horizon"]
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
            e, lo, hi = mean_ci(errors[n])
            gated = n >= from_horizon
            ok = nonfinite == 0 and errors[n].size > 0 and (not gated or e <= max_error)
            rows.append(
                {
                    "N": n,
                    "e": e,
                    "ci_low": lo,
                    "ci_high": hi,
                    "abs_error_max": float(np.max(raw)) if raw.size else float("nan"),
                    "abs_error_p95": float(np.percentile(raw, 95)) if raw.size else float("nan"),
                    "samples": int(errors[n].size),
                    "excluded_failed_solves": int(np.sum(~solved)),
                    "nonfinite_policy_outputs": nonfinite,
                    "threshold": max_error if gated else None,
                    "passed": bool(ok),
                }
            )
        keys = ("N", "e", "ci_low", "ci_high", "abs_error_max", "abs_error_p95", "samples", "passed")
        return Section(
            passed=all(r["passed"] for r in rows),
            summary=[{k: r[k] for k in keys} for r in rows],
            details={
                "control_range": span.tolist(),
                "max_error": max_error,
                "from_horizon": from_horizon,
                "horizons": rows,
            },
        )

    def figures(self, section: Section, ctx: Context) -> list[str]:
        rows = section.details["horizons"]
        series = {
            "label": f"e_N ({ctx.policy.name})",
            "y": [r["e"] for r in rows],
            "lo": [r["ci_low"] for r in rows],
            "hi": [r["ci_high"] for r in rows],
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
            "95% Student-t CI; abs_error_* are unnormalised."
        )
