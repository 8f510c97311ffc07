"""Path-constraint satisfaction ``h(x_i, u_{i-1}) <= 0`` of the policy and of exact MPC.

Two modes, each for the policy and for exact MPC, every state reached by the model:

* open loop: for each N of the run, the policy's shrinking-horizon rollout from the dataset's
  ``x0`` (:func:`harness.simulation.shrinking_horizon_rollout`) and the dataset's stored optimal
  sequences (samples without a certified optimum are counted, not checked);
* closed loop: the closed_loop check's runs (nominal model, every ``--cycles`` c, MPC at N = c,
  taken from :attr:`~harness.checks.base.Context.mpc_closed_loops` when that check solved them;
  failed MPC solves are applied, counted and checked).

A step violates when ``max_j h_j > constraint_tol`` (a non-finite ``h`` is a violation), a trajectory
when any of its steps does. The independent trials are the initial states (drawn i.i.d.), not the
steps: the steps of one trajectory are strongly correlated. So per mode and controller: the
initial states n, those whose trajectory violates (at any N, or any c, of the run) k, k/n and the
one-sided 95% Clopper-Pearson upper bound on the probability that an initial state drawn from the
same distribution gives a violating trajectory; beside it, descriptive and with no bound, the steps,
violating steps and their share; and the largest ``h_j`` per constraint. The gate is the policy's
share of violating steps (``<= max_violation_share``, default 0: no violation at all); MPC's rows are
shown beside it, not gated. Control bounds are the bounds check's job.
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
#: confidence level of the one-sided upper bound on the share of violating trajectories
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
    units: np.ndarray | None = None,
) -> dict[str, Any]:
    """Violations in constraint values ``h (K, ..., n_h)``, one row of ``n_h`` a step, each step on the
    trajectory of one initial state: ``h``'s first index, or ``units`` (one id per step, in ``h``'s
    order) when rollouts of several lengths are pooled. A step violates when max_j h_j > ``tol`` (or
    h is not finite), a trajectory when one of its steps does.

    Per initial state, the i.i.d. trials: ``trajectories`` n, ``violating_trajectories`` k,
    ``trajectory_share`` k/n, ``trajectory_ucb95`` (one-sided 95% Clopper-Pearson upper bound on
    the probability that a drawn initial state gives a violating trajectory), ``trajectory_upper``
    (the same at ``confidence`` 1 - ``delta``) and the ``guarantee`` verdict on them (its eps is not
    used). Per step, descriptive (the steps of one trajectory are correlated: no bound): ``steps``,
    ``violating_steps``, ``step_share``, ``nonfinite``. And the largest h_j per name."""
    h = np.asarray(h, dtype=float)
    rows = h.reshape(-1, len(names))
    if units is None:
        units = np.repeat(np.arange(h.shape[0]), rows.shape[0] // h.shape[0] if h.shape[0] else 0)
    units = np.asarray(units).reshape(-1)
    if units.size != rows.shape[0]:
        raise ValueError(f"tally needs an initial state per step, got {units.size} for {rows.shape[0]} steps")
    finite = np.all(np.isfinite(rows), axis=1)
    worst = worst_h(rows, len(names))
    ids, where = np.unique(units, return_inverse=True)
    per_state = np.full(ids.size, -np.inf)
    np.maximum.at(per_state, where, worst)  # a trajectory is as bad as its worst step
    ex = exceedance(per_state, tol, delta)
    steps, violating = worst.size, int(np.sum(~(worst <= tol)))
    return {
        "trajectories": ex["n"],
        "violating_trajectories": ex["k"],
        "trajectory_share": ex["share"],
        "trajectory_ucb95": clopper_pearson_upper(ex["k"], ex["n"], LEVEL),
        "trajectory_upper": ex["upper"],
        "confidence": ex["confidence"],
        "guarantee": certify(per_state, guarantee, eps=tol) if guarantee is not None else None,
        "steps": steps,
        "violating_steps": violating,
        "step_share": violating / steps if steps else float("nan"),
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
                ok = bool(t["steps"] and t["step_share"] <= gate) if who == "policy" else None
                n = t["trajectories"]
                rows.append(
                    {
                        "mode": mode,
                        "controller": ctx.policy.name if who == "policy" else f"MPC {runs['mpc_solver']}",
                        **{k: t[k] for k in ("trajectories", "violating_trajectories", "trajectory_share")},
                        "trajectory_ucb95": t["trajectory_ucb95"],
                        # the bound at 1 - guarantee_delta, unless that is trajectory_ucb95 again
                        **(
                            {f"trajectory_ub{t['confidence']:.3g}": f"{t['trajectory_upper']:.3g} (n={n})"}
                            if not math.isclose(t["confidence"], LEVEL)
                            else {}
                        ),
                        **({"guarantee": certificate_text(t["guarantee"])} if t["guarantee"] else {}),
                        **{k: t[k] for k in ("steps", "violating_steps", "step_share", "nonfinite")},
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
        h_policy, h_mpc, mpc_samples, per_horizon = [], [], [], []
        for n in bar(ctx.horizons, desc="constraints (open loop)", unit="N", progress=ctx.progress):
            u = shrinking_horizon_rollout(ctx.policy, data.x0, data.ref, n)
            solved = data.success[n]
            u_star = data.u[n][solved]
            hp = pb.path_constraints(pb.rollout(data.x0, u), u)
            hm = pb.path_constraints(pb.rollout(data.x0[solved], u_star), u_star)
            h_policy.append(hp)  # (samples, n, n_h): every sample's rollout
            h_mpc.append(hm.reshape(-1, pb.n_h))  # the solved samples' only: pooled by sample below
            mpc_samples.append(np.repeat(np.nonzero(solved)[0], n))
            per_horizon.append(
                {
                    "N": n,
                    "policy": tally(hp, names, tol, delta, ctx.settings.guarantee),
                    "mpc": tally(hm, names, tol, delta, ctx.settings.guarantee),
                    "mpc_failed": int(np.sum(~solved)),
                }
            )
        g = ctx.settings.guarantee
        return {
            "mpc_solver": data.solver,
            # per sample: its rollouts at every N of the run, one trajectory (violating if any does)
            "policy": tally(np.concatenate(h_policy, axis=1), names, tol, delta, g),
            "mpc": tally(np.concatenate(h_mpc), names, tol, delta, g, units=np.concatenate(mpc_samples)),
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
        hp, hm = pb.path_constraints(x_pol, u_pol), pb.path_constraints(x_mpc, u_mpc)  # (C, K, steps, n_h)
        g = ctx.settings.guarantee
        return {
            "mpc_solver": ctx.settings.mpc_solver,
            "mpc_source": mpc_sources(ctx, "model", cycles, before),
            "steps_per_run": steps,
            # per initial state: its closed loops at every c (violating if any does)
            "policy": tally(np.moveaxis(hp, 1, 0), names, tol, delta, g),
            "mpc": tally(np.moveaxis(hm, 1, 0), names, tol, delta, g),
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
        cycles, horizons = ", ".join(map(str, ctx.cycles)), ", ".join(map(str, ctx.horizons))
        states = (
            f"initial states drawn as those of {ctx.settings.initial_states_file} were (if i.i.d.)"
            if ctx.settings.initial_states_file
            else "initial states drawn from the problem's sampler"
        )
        points = (
            "the points drawn from the dataset's sampler"
            if ctx.dataset_sampler
            else "points drawn as the dataset's were (a points file: if i.i.d.)"
        )
        return (
            f"Path constraints h_j(x_i, u_(i-1)) <= 0 ({', '.join(d['constraint_names'])}) at every step, on "
            "the model: open loop = the policy's shrinking-horizon rollouts and the dataset's optimal "
            f"sequences from its x0 for N = {horizons}; closed loop = the "
            f"closed_loop runs ({len(ctx.x0)} initial states x {ctx.settings.steps} steps x c = "
            f"{cycles}; MPC {sources_text(d['closed_loop']['mpc_source'])}). "
            f"A step violates when max_j h_j > {d['constraint_tol']:g} (non-finite h counts as a "
            "violation), a trajectory when one of its steps does. The trials are the initial states "
            "(i.i.d.), not the steps, which are correlated along a trajectory: trajectories counts "
            "initial states (open loop: dataset samples, each with its rollouts at every N; closed "
            "loop: initial states, each with its loops at every c), violating_trajectories those with "
            "a violation, and trajectory_ucb95 is their share's one-sided 95% Clopper-Pearson upper "
            f"bound: with 95% confidence at most trajectory_ucb95 of the {states} give a closed loop "
            f"(at some c = {cycles}) that violates a path constraint, and open loop, at most that "
            f"share of {points} give a rollout (at some N = {horizons}) that does. steps, "
            "violating_steps and step_share describe the steps, with no bound. "
            f"Passes when each of the policy's step shares <= {d['max_violation_share']:g}; MPC's rows are "
            "shown for comparison, not gated (mpc_failed: open loop, samples without a certified "
            "optimum, not checked; closed loop, uncertified solves, applied and checked). max h[...] is "
            "the largest h_j seen (> 0: violated by that much). trajectory_ub<1 - guarantee_delta> (a column "
            "only when guarantee_delta is not 0.05) is the same bound at that confidence, with its n."
            + guarantee_description(d["guarantee"] and {**d["guarantee"], "eps": d["constraint_tol"]})
        )
