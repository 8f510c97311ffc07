"""Check 2: Bellman consistency of a policy, through its shrinking-horizon rollout.

For each sample and N the policy drives ``x0`` with ``u_{i-1} = pi^{N-i+1}(x_{i-1}, r_{i:N})``,
i = 1..N: the sequence an optimal recurrent policy produces if it learned the principle of
optimality. Its cost ``V(x0, r, N; theta)`` is compared with the stored optimum ``V*`` and the
controls with the stored optimal sequence ``u^N_{i-1}*``. A fixed-horizon network answers
every ``N-i+1`` with the same map, so both gaps grow away from its own horizon.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from harness.ops import numpy_ops
from harness.report import mean_ci, plot_series
from policies.base import Policy

if TYPE_CHECKING:
    from harness.dataset import DatasetArrays


def shrinking_horizon_rollout(policy: Policy, x0: np.ndarray, ref: np.ndarray, horizon: int) -> np.ndarray:
    """Controls ``(S, N, n_u)`` of the rollout; step i calls the policy with the N-i+1 remaining refs."""
    problem, x, us = policy.problem, np.asarray(x0, dtype=float), []
    for i in range(1, horizon + 1):
        u = policy.controls(x, ref[:, i - 1 : horizon])[:, horizon - i]
        us.append(u)
        x = problem.step(x, u, numpy_ops)
    return np.stack(us, axis=1)


def check_bellman_policy(
    policy: Policy,
    data: DatasetArrays,
    horizons: list[int],
    out_dir: Path,
    max_cost_gap: float = 0.05,
    progress: bool = True,
) -> dict[str, Any]:
    """Cost gap ``V/V* - 1`` and sequence error per N; passes when every mean gap <= ``max_cost_gap``."""
    problem, rows = policy.problem, []
    for n in tqdm(horizons, desc="bellman (policy rollouts)", unit="N", disable=not progress):
        u = shrinking_horizon_rollout(policy, data.x0, data.ref, n)
        v = problem.cost(data.x0, u, data.ref[:, :n])
        v_star = data.cost[n]
        usable = data.success[n] & np.isfinite(v_star) & (v_star > 0)
        finite = np.all(np.isfinite(u), axis=(1, 2)) & np.isfinite(v)
        gap = v[usable] / v_star[usable] - 1.0
        seq = np.abs(u - data.u[n]).max(axis=(1, 2))[usable]
        mean, lo, hi = mean_ci(gap)
        ok = bool(gap.size and np.all(finite[usable]) and mean <= max_cost_gap)
        rows.append(
            {
                "N": n,
                "cost_gap_mean": mean,
                "cost_gap_ci_low": lo,
                "cost_gap_ci_high": hi,
                "cost_gap_max": float(np.max(gap)) if gap.size else float("nan"),
                "cost_gap_min": float(np.min(gap)) if gap.size else float("nan"),
                "sequence_error_max": float(np.max(seq)) if seq.size else float("nan"),
                "sequence_error_mean": float(np.mean(seq)) if seq.size else float("nan"),
                "samples": int(gap.size),
                "excluded": int(np.sum(~usable)),
                "nonfinite_rollouts": int(np.sum(usable & ~finite)),
                "passed": ok,
            }
        )
    ns = [r["N"] for r in rows]
    figures = [
        plot_series(
            out_dir / "bellman_cost_gap.png",
            ns,
            [
                {
                    "label": f"V/V* - 1 ({policy.name})",
                    "y": [r["cost_gap_mean"] for r in rows],
                    "lo": [r["cost_gap_ci_low"] for r in rows],
                    "hi": [r["cost_gap_ci_high"] for r in rows],
                }
            ],
            "horizon N",
            "cost gap",
            "Shrinking-horizon rollout: cost gap with 95% CI",
            threshold=max_cost_gap,
            logy=True,
        ),
        plot_series(
            out_dir / "bellman_sequence_error.png",
            ns,
            [
                {"label": "max |u - u*|", "y": [r["sequence_error_max"] for r in rows]},
                {
                    "label": "mean over samples of max_i |u - u*|",
                    "y": [r["sequence_error_mean"] for r in rows],
                },
            ],
            "horizon N",
            "sequence error",
            "Shrinking-horizon rollout against the optimal sequence",
            logy=True,
        ),
    ]
    keys = ("N", "cost_gap_mean", "cost_gap_max", "sequence_error_max", "samples", "passed")
    return {
        "passed": all(r["passed"] for r in rows),
        "description": (
            "Rollout u_{i-1} = pi^{N-i+1}(x_{i-1}, r_{i:N}) from x0; cost gap V/V* - 1 (mean must be <= "
            f"{max_cost_gap:g} for every N) and sequence error max_i |u_{{i-1}} - u^N_{{i-1}}*| against the "
            "stored optimum (reported, not gated). Samples with failed or zero-cost optima are excluded."
        ),
        "max_cost_gap": max_cost_gap,
        "horizons": rows,
        "summary": [{k: r[k] for k in keys} for r in rows],
        "figures": figures,
    }
