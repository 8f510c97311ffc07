"""Check 1: the paper's policy error ``e_N`` per horizon, with a 95% CI and the raw error tail.

``e_N`` is the mean over samples of ``|u0*^N - pi^N| / (u*_max - u*_min)``, the range taken over
all samples and horizons of the dataset (:func:`harness.metrics.control_range`). Samples whose
exact solve failed are excluded and counted; a non-finite policy output fails its horizon.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from harness.metrics import control_range, normalised_errors
from harness.report import mean_ci, plot_series
from policies.base import Policy

if TYPE_CHECKING:
    from harness.dataset import DatasetArrays


def check_policy_error(
    policy: Policy,
    data: DatasetArrays,
    horizons: list[int],
    out_dir: Path,
    max_error: float = 0.02,
    from_horizon: int = 5,
) -> dict[str, Any]:
    """``e_N`` for every N in ``horizons``; passes when ``e_N <= max_error`` for all N >= ``from_horizon``."""
    u0_star = data.u0()
    span = control_range(u0_star)
    u_policy = policy.controls(data.x0, data.ref[:, : max(horizons)])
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
    figure = plot_series(
        out_dir / "policy_error.png",
        horizons,
        [
            {
                "label": f"e_N ({policy.name})",
                "y": [r["e"] for r in rows],
                "lo": [r["ci_low"] for r in rows],
                "hi": [r["ci_high"] for r in rows],
            }
        ],
        "horizon N",
        "policy error e_N",
        "Policy error with 95% CI",
        threshold=max_error,
        logy=True,
    )
    keys = ("N", "e", "ci_low", "ci_high", "abs_error_max", "abs_error_p95", "samples", "passed")
    return {
        "passed": all(r["passed"] for r in rows),
        "description": (
            f"e_N = mean |u0*^N - pi^N| / (u*_max - u*_min) with u*_max - u*_min = {span.tolist()} over "
            f"all samples and horizons; threshold e_N <= {max_error:g} for N >= {from_horizon}; "
            "95% Student-t CI; abs_error_* are unnormalised."
        ),
        "control_range": span.tolist(),
        "max_error": max_error,
        "from_horizon": from_horizon,
        "horizons": rows,
        "summary": [{k: r[k] for k in keys} for r in rows],
        "figures": [figure],
    }
