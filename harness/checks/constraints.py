"""Path-constraint satisfaction ``h(x_i, u_{i-1}) <= 0`` of the policy and of exact MPC.

Two modes, each for the policy and for exact MPC, every state reached by the model:

* open loop: for each N of the run, the policy's shrinking-horizon rollout from the dataset's
  ``x0`` (:func:`harness.simulation.shrinking_horizon_rollout`) and the dataset's stored optimal
  sequences (samples without a certified optimum are counted, not checked);
* closed loop: the closed_loop check's runs (nominal model, every ``--cycles`` c, MPC at N = c,
  taken from :attr:`~harness.checks.base.Context.mpc_closed_loops` when that check solved them;
  failed MPC solves are applied, counted and checked).

A step violates when ``max_j h_j > constraint_tol`` (a non-finite ``h`` is a violation). Per mode and
controller: steps n, violating steps k, k/n, the one-sided 95% Clopper-Pearson upper bound on the
violation probability (steps taken as independent trials) and the largest ``h_j`` per constraint.
The gate is the policy's share (``<= max_violation_share``, default 0); MPC's rows are shown beside
it, not gated. Control bounds are the bounds check's job.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from harness.checks.base import Check, Context, Section, Threshold
from harness.checks.closed_loop import mpc_loops, mpc_sources, policy_runs, sources_text, validate_closed_loop
from harness.plants import parse_plant
from harness.progress import bar
from harness.report import plot_series
from harness.simulation import reference_values, shrinking_horizon_rollout
from harness.stats import (
    GUARANTEE_DELTA,
    Guarantee,
    certificate_text,
    certify,
    clopper_pearson_upper,
    exceedance,
    guarantee_description,
)

CONSTRAINT_TOL = Threshold(
    "constraint_tol", 1e-6, "A step violates a path constraint when max_j h_j > this.", low=0
)
MAX_VIOLATION_SHARE = Threshold(
    "max_violation_share",
    0.0,
    "Largest share of the policy's steps violating a path constraint.",
    low=0,
    high=1,
)
#: confidence level of the one-sided upper bound on the violation probability
LEVEL = 0.95
NO_CONSTRAINTS = "no path constraints: the problem declares none, nothing to check"


def worst_h(h: np.ndarray, n_h: int) -> np.ndarray:
    """``max_j h_j`` per step of ``h (..., n_h)``, flattened; a non-finite row is +inf (a violation)."""
    rows = np.asarray(h, dtype=float).reshape(-1, n_h)
    return np.where(np.all(np.isfinite(rows), axis=1), np.max(rows, axis=1, initial=-np.inf), np.inf)


def tally(
    h: np.ndarray,
    names: tuple[str, ...],
    tol: float,
    delta: float = 1 - LEVEL,
    guarantee: Guarantee | None = None,
) -> dict[str, Any]:
    """Counts of constraint values ``h (..., n_h)`` (one row a step): steps, violating steps (max_j h_j
    > tol, or a non-finite h), their share and its 95% upper bound, the upper bound at 1 - ``delta``,
    the ``guarantee`` verdict on violations (its eps is not used: a violation is max_j h_j > tol), and
    the largest h_j per name."""
    rows = np.asarray(h, dtype=float).reshape(-1, len(names))
    finite = np.all(np.isfinite(rows), axis=1)
    worst = worst_h(rows, len(names))
    ex = exceedance(worst, tol, delta)
    n, k = ex["n"], ex["k"]
    return {
        "steps": n,
        "violating": k,
        "share": ex["share"],
        "share_ucb95": clopper_pearson_upper(k, n, LEVEL),
        "share_upper": ex["upper"],
        "confidence": ex["confidence"],
        "guarantee": certify(worst, guarantee, eps=tol) if guarantee is not None else None,
        "nonfinite": int(np.sum(~finite)),
        "max_h": {
            name: float(np.max(rows[finite, j])) if finite.any() else float("nan")
            for j, name in enumerate(names)
        },
    }


def max_h_per_step(h: np.ndarray) -> list[float]:
    """``max_j h_j`` at each closed-loop step, the max over cycles and states: ``h (C, K, steps, n_h)``."""
    per_step = np.where(np.isfinite(h), h, np.nan).max(axis=-1)
    worst = np.full(per_step.shape[-1], np.nan)
    seen = np.isfinite(per_step).any(axis=(0, 1))
    worst[seen] = np.nanmax(per_step[..., seen], axis=(0, 1))
    return worst.tolist()


class ConstraintCheck(Check):
    name = "constraints"
    needs = frozenset({"dataset", "closed_loop", "solver"})
    thresholds = (CONSTRAINT_TOL, MAX_VIOLATION_SHARE, GUARANTEE_DELTA)
    in_all = True

    def validate(self, ctx: Context) -> None:
        if ctx.problem.n_h:
            validate_closed_loop(ctx)

    def run(self, ctx: Context) -> Section:
        """Both modes for both controllers; passes when every policy share <= ``max_violation_share``."""
        pb = ctx.problem
        if not pb.n_h:
            return Section(
                passed=True,
                summary=[{"constraints": NO_CONSTRAINTS, "passed": True}],
                details={"constraint_names": [], "skipped": NO_CONSTRAINTS},
            )
        tol, gate = ctx.thresholds["constraint_tol"], ctx.thresholds["max_violation_share"]
        open_loop, closed_loop = self._open_loop(ctx, tol), self._closed_loop(ctx, tol)
        rows = []
        for mode, runs in (("open loop", open_loop), ("closed loop", closed_loop)):
            for who in ("policy", "mpc"):
                t = runs[who]
                ok = bool(t["steps"] and t["share"] <= gate) if who == "policy" else None
                rows.append(
                    {
                        "mode": mode,
                        "controller": ctx.policy.name if who == "policy" else f"MPC {runs['mpc_solver']}",
                        **{k: t[k] for k in ("steps", "violating", "share", "share_ucb95", "nonfinite")},
                        # the bound at 1 - guarantee_delta, unless that is share_ucb95 again
                        **(
                            {f"share_ub{t['confidence']:.3g}": f"{t['share_upper']:.3g} (n={t['steps']})"}
                            if not math.isclose(t["confidence"], LEVEL)
                            else {}
                        ),
                        **({"guarantee": certificate_text(t["guarantee"])} if t["guarantee"] else {}),
                        "mpc_failed": runs["mpc_failed"] if who == "mpc" else None,
                        **{f"max h[{name}]": v for name, v in t["max_h"].items()},
                        "passed": ok,
                    }
                )
        return Section(
            passed=all(row["passed"] for row in rows if row["passed"] is not None),
            summary=rows,
            details={
                "constraint_names": list(pb.constraint_names),
                "skipped": None,
                "constraint_tol": tol,
                "max_violation_share": gate,
                "level": LEVEL,
                "guarantee_delta": ctx.thresholds[GUARANTEE_DELTA.name],
                "guarantee": ctx.settings.guarantee and dataclasses.asdict(ctx.settings.guarantee),
                "open_loop": open_loop,
                "closed_loop": closed_loop,
            },
        )

    @staticmethod
    def _open_loop(ctx: Context, tol: float) -> dict[str, Any]:
        """Every N: the policy's shrinking-horizon rollout and the stored optima, on the model."""
        pb, data, names = ctx.problem, ctx.data, ctx.problem.constraint_names
        delta = ctx.thresholds[GUARANTEE_DELTA.name]
        h_policy, h_mpc, per_horizon = [], [], []
        for n in bar(ctx.horizons, desc="constraints (open loop)", unit="N", progress=ctx.progress):
            u = shrinking_horizon_rollout(ctx.policy, data.x0, data.ref, n)
            solved = data.success[n]
            u_star = data.u[n][solved]
            hp = pb.path_constraints(pb.rollout(data.x0, u), u)
            hm = pb.path_constraints(pb.rollout(data.x0[solved], u_star), u_star)
            h_policy.append(hp.reshape(-1, pb.n_h))
            h_mpc.append(hm.reshape(-1, pb.n_h))
            per_horizon.append(
                {
                    "N": n,
                    "policy": tally(hp, names, tol, delta, ctx.settings.guarantee),
                    "mpc": tally(hm, names, tol, delta, ctx.settings.guarantee),
                    "mpc_failed": int(np.sum(~solved)),
                }
            )
        return {
            "mpc_solver": data.solver,
            "policy": tally(np.concatenate(h_policy), names, tol, delta, ctx.settings.guarantee),
            "mpc": tally(np.concatenate(h_mpc), names, tol, delta, ctx.settings.guarantee),
            "mpc_failed": sum(row["mpc_failed"] for row in per_horizon),
            "horizons": per_horizon,
        }

    @staticmethod
    def _closed_loop(ctx: Context, tol: float) -> dict[str, Any]:
        """The closed_loop check's runs on the model (MPC reused from the run when it has them)."""
        pb, steps, cycles, names = ctx.problem, ctx.settings.steps, ctx.cycles, ctx.problem.constraint_names
        delta = ctx.thresholds[GUARANTEE_DELTA.name]
        r = reference_values(ctx.reference, pb.dt, steps + max(cycles) + 1)
        before = {c: ("model", c) in ctx.mpc_closed_loops for c in cycles}
        x0 = np.asarray(ctx.x0, dtype=float)
        x_pol, u_pol = policy_runs(ctx.policy, parse_plant("model", pb), x0, r, steps, cycles, ctx.progress)
        x_mpc, u_mpc, failures = mpc_loops(ctx, "model", r, cycles)
        hp, hm = pb.path_constraints(x_pol, u_pol), pb.path_constraints(x_mpc, u_mpc)
        return {
            "mpc_solver": ctx.settings.mpc_solver,
            "mpc_source": mpc_sources(ctx, "model", cycles, before),
            "steps_per_run": steps,
            "policy": tally(hp, names, tol, delta, ctx.settings.guarantee),
            "mpc": tally(hm, names, tol, delta, ctx.settings.guarantee),
            "mpc_failed": int(failures.sum()),
            "cycles": [
                {
                    "c": c,
                    "policy": tally(hp[i], names, tol, delta),
                    "mpc": tally(hm[i], names, tol, delta),
                    "mpc_failed": int(failures[i].sum()),
                }
                for i, c in enumerate(cycles)
            ],
            "max_h_per_step": {"policy": max_h_per_step(hp), "mpc": max_h_per_step(hm)},
        }

    def figures(self, section: Section, ctx: Context) -> list[str]:
        d = section.details
        if d["skipped"]:
            return []
        loop = d["closed_loop"]
        worst = {who: np.asarray(y, dtype=float) for who, y in loop["max_h_per_step"].items()}
        series = [
            {"label": f"policy {ctx.policy.name}", "y": worst["policy"]},
            {"label": f"MPC {loop['mpc_solver']}, N = c", "y": worst["mpc"]},
        ]
        return [
            plot_series(
                ctx.out / "constraints_closed_loop.png", np.arange(1, loop["steps_per_run"] + 1), series,
                "closed-loop step i", "max_j h_j(x_i, u_(i-1))",
                f"Path constraints in closed loop (> 0: violated)\nmax over {len(ctx.x0)} states and "
                f"c = {', '.join(map(str, ctx.cycles))}",
                threshold=d["constraint_tol"], logy=True,
            )
        ]  # fmt: skip

    def describe(self, section: Section, ctx: Context) -> str:
        d = section.details
        if d["skipped"]:
            return f"Passes: {d['skipped']}."
        return (
            f"Path constraints h_j(x_i, u_(i-1)) <= 0 ({', '.join(d['constraint_names'])}) at every step, on "
            "the model: open loop = the policy's shrinking-horizon rollouts and the dataset's optimal "
            f"sequences from its x0 for N = {', '.join(map(str, ctx.horizons))}; closed loop = the "
            f"closed_loop runs ({len(ctx.x0)} initial states x {ctx.settings.steps} steps x c = "
            f"{', '.join(map(str, ctx.cycles))}; MPC {sources_text(d['closed_loop']['mpc_source'])}). "
            f"A step violates when max_j h_j > {d['constraint_tol']:g} (non-finite h counts as a "
            "violation). share_ucb95 is "
            "the one-sided 95% Clopper-Pearson upper bound on the violation probability, treating steps "
            "as independent trials (steps of one trajectory are correlated: read it as indicative). "
            f"Passes when each of the policy's shares <= {d['max_violation_share']:g}; MPC's rows are shown "
            "for comparison, not gated (mpc_failed: open loop, samples without a certified optimum, not "
            "checked; closed loop, uncertified solves, applied and checked). max h[...] is the largest "
            "h_j seen (> 0: violated by that much). share_ub<1 - guarantee_delta> is the same bound at "
            "confidence 1 - guarantee_delta, with its n."
            + guarantee_description(d["guarantee"] and {**d["guarantee"], "eps": d["constraint_tol"]})
        )
