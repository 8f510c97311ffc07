"""Checks 3 and 4: closed-loop cost ``L`` of a policy against exact receding-horizon MPC.

From each initial state the controller runs ``steps`` steps on a plant (the model itself, or a
mismatched one from :mod:`harness.plants`); at step k it sees ``r_{k+1..k+c}``, where
``r_i = r(t_i)``, ``t_i = i dt`` and ``x_0`` is at ``t = 0``. The cost is the model's
``L = sum_{i=1..steps} l(x_i, r_i, u_{i-1})``. The policy runs vectorised over initial states;
MPC at ``N = c`` (warm-started with its shifted previous solution, on the nominal model) runs one
task per (initial state, c) on an executor from :func:`harness.parallel.executor`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from concurrent.futures import Executor, as_completed
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from harness.ops import numpy_ops
from harness.parallel import InlineExecutor, cached_solver
from harness.plants import Plant, parse_plant
from harness.problems import Problem, get_problem
from harness.report import mean_ci, plot_series, plot_tracking
from policies.base import Policy

#: cycle counts shown in the tracking figure (the paper's c = 5, 7, ..., 15), when present
TRACKING_CYCLES = (5, 7, 9, 11, 13, 15)


def reference_values(reference: Callable[[np.ndarray], np.ndarray], dt: float, count: int) -> np.ndarray:
    """``r(t_i)`` for i = 0..count-1 as ``(count, n_r)`` (row i is the reference of ``x_i``)."""
    r = np.asarray(reference(np.arange(count) * dt), dtype=float)
    return r.reshape(count, -1)


def simulate_policy(
    policy: Policy, plant: Plant, x0: np.ndarray, r: np.ndarray, steps: int, cycles: int
) -> tuple[np.ndarray, np.ndarray]:
    """States ``(K, steps+1, n_x)`` and controls ``(K, steps, n_u)`` of the policy at ``cycles``."""
    xs, us = [np.asarray(x0, dtype=float)], []
    k_states = xs[0].shape[0]
    for k in range(steps):
        ref = np.broadcast_to(r[k + 1 : k + 1 + cycles], (k_states, cycles, r.shape[1]))
        u = policy.controls(xs[-1], ref)[:, cycles - 1]
        us.append(u)
        xs.append(plant.step(xs[-1], u))
    return np.stack(xs, axis=1), np.stack(us, axis=1)


def simulate_mpc(
    problem_spec: dict[str, Any],
    plant_spec: str,
    solver: str,
    options: dict[str, Any],
    x0: np.ndarray,
    r: np.ndarray,
    steps: int,
    cycles: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Exact MPC at ``N = cycles`` from one state: states, controls and the number of failed solves.

    A failed solve's last iterate is applied (as a real controller would) and counted.
    """
    plant = _cached_plant(json.dumps(problem_spec, sort_keys=True), plant_spec)
    slv = cached_solver(problem_spec, solver, options)
    xs, us, failures, warm = [np.asarray(x0, dtype=float)], [], 0, None
    for k in range(steps):
        sol = slv.solve(xs[-1], r[k + 1 : k + 1 + cycles], cycles, warm=warm)
        failures += not sol.success
        us.append(sol.u[0])
        xs.append(plant.step(xs[-1], sol.u[0]))
        warm = dataclasses.replace(sol, u=sol.u[1:]) if cycles > 1 else sol
    return np.stack(xs), np.stack(us), failures


@lru_cache(maxsize=16)
def _cached_plant(problem_spec: str, plant_spec: str) -> Plant:
    """One plant per process and spec: an RK4 plant compiles its CasADi step once, not per task."""
    return parse_plant(plant_spec, get_problem(json.loads(problem_spec)))


def closed_loop_cost(problem: Problem, x: np.ndarray, u: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``L = sum_{i=1..T} l(x_i, r_i, u_{i-1})`` per trajectory: ``x (K, T+1, n_x)``, ``u (K, T, n_u)``."""
    steps = u.shape[1]
    return problem.utility(x[:, 1:], r[1 : steps + 1], u, numpy_ops).sum(axis=-1)


def _run_mpc(
    problem: Problem,
    plant_spec: str,
    x0: np.ndarray,
    r: np.ndarray,
    steps: int,
    cycles: list[int],
    solver: str,
    options: dict[str, Any],
    pool: Executor,
    progress: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    k_states = x0.shape[0]
    x = np.empty((len(cycles), k_states, steps + 1, problem.n_x))
    u = np.empty((len(cycles), k_states, steps, problem.n_u))
    failures = np.zeros((len(cycles), k_states), dtype=int)
    futures = {
        pool.submit(simulate_mpc, problem.spec, plant_spec, solver, options, x0[j], r, steps, c): (i, j)
        for i, c in reversed(list(enumerate(cycles)))  # longest horizons first: less idle tail
        for j in range(k_states)
    }
    bar = tqdm(
        as_completed(futures),
        total=len(futures),
        desc=f"MPC closed loop ({plant_spec})",
        unit="run",
        disable=not progress,
    )
    for future in bar:
        i, j = futures[future]
        x[i, j], u[i, j], failures[i, j] = future.result()
    return x, u, failures


def check_closed_loop(
    policy: Policy,
    x0: np.ndarray,
    reference: Callable[[np.ndarray], np.ndarray],
    steps: int,
    cycles: list[int],
    out_dir: Path,
    plant_spec: str = "model",
    mpc_solver: str = "ipopt",
    mpc_options: dict[str, Any] | None = None,
    pool: Executor | None = None,
    max_cost_ratio: float = 0.05,
    from_cycles: int = 7,
    name: str = "closed_loop",
    progress: bool = True,
) -> dict[str, Any]:
    """L of policy and MPC per cycle count; passes when ``|L_policy/L_mpc - 1| <= max_cost_ratio``
    (ratio of the means) for every c >= ``from_cycles``."""
    problem = policy.problem
    plant = parse_plant(plant_spec, problem)
    r = reference_values(reference, problem.dt, steps + max(cycles) + 1)
    x0 = np.asarray(x0, dtype=float)
    start = time.perf_counter()
    runs = [
        simulate_policy(policy, plant, x0, r, steps, c)
        for c in tqdm(cycles, desc=f"policy closed loop ({plant_spec})", unit="c", disable=not progress)
    ]
    policy_s = time.perf_counter() - start
    start = time.perf_counter()
    x_mpc, u_mpc, failures = _run_mpc(
        problem,
        plant_spec,
        x0,
        r,
        steps,
        cycles,
        mpc_solver,
        dict(mpc_options or {}),
        pool or InlineExecutor(),
        progress,
    )
    mpc_s = time.perf_counter() - start
    x_pol = np.stack([run[0] for run in runs])
    u_pol = np.stack([run[1] for run in runs])
    rows = []
    for i, c in enumerate(cycles):
        lp, lm = (
            closed_loop_cost(problem, x_pol[i], u_pol[i], r),
            closed_loop_cost(problem, x_mpc[i], u_mpc[i], r),
        )
        p_mean, p_lo, p_hi = mean_ci(lp)
        m_mean, m_lo, m_hi = mean_ci(lm)
        ratio = p_mean / m_mean if m_mean > 0 else float("nan")
        gated = c >= from_cycles
        ok = bool(np.all(np.isfinite(lp))) and (not gated or abs(ratio - 1.0) <= max_cost_ratio)
        rows.append(
            {
                "c": c,
                "L_policy_mean": p_mean,
                "L_policy_ci": [p_lo, p_hi],
                "L_mpc_mean": m_mean,
                "L_mpc_ci": [m_lo, m_hi],
                "ratio": ratio,
                "L_policy_median": float(np.median(lp)),
                "L_mpc_median": float(np.median(lm)),
                "L_policy_max_rel_diff": float(np.max(np.abs(lp - lm) / np.maximum(lm, 1e-300))),
                "mpc_failed_solves": int(failures[i].sum()),
                "threshold": max_cost_ratio if gated else None,
                "passed": ok,
            }
        )
    t = np.arange(steps + 1) * problem.dt
    np.savez_compressed(
        out_dir / f"{name}_trajectories.npz",
        cycles=np.asarray(cycles), t=t, r=r[: steps + 1], x0=x0,
        x_policy=x_pol.astype(np.float32), u_policy=u_pol.astype(np.float32),
        x_mpc=x_mpc.astype(np.float32), u_mpc=u_mpc.astype(np.float32),
    )  # fmt: skip
    shown = [c for c in cycles if c in TRACKING_CYCLES] or [max(cycles)]
    tracking = {
        c: {
            "y_policy": x_pol[cycles.index(c), 0, :, 0],
            "y_mpc": x_mpc[cycles.index(c), 0, :, 0],
            "u_policy": u_pol[cycles.index(c), 0, :, 0],
            "u_mpc": u_mpc[cycles.index(c), 0, :, 0],
        }
        for c in shown
    }
    figures = [
        plot_series(
            out_dir / f"{name}_cost.png",
            cycles,
            [
                {
                    "label": f"policy {policy.name}",
                    "y": [row["L_policy_mean"] for row in rows],
                    "lo": [row["L_policy_ci"][0] for row in rows],
                    "hi": [row["L_policy_ci"][1] for row in rows],
                },
                {
                    "label": f"MPC {mpc_solver}, N = c",
                    "y": [row["L_mpc_mean"] for row in rows],
                    "lo": [row["L_mpc_ci"][0] for row in rows],
                    "hi": [row["L_mpc_ci"][1] for row in rows],
                },
            ],
            "cycles c (MPC horizon N = c)",
            f"L over {steps} steps",
            f"Closed-loop cost, plant {plant_spec}\nmean and 95% CI over {x0.shape[0]} states",
        ),
        plot_tracking(out_dir / f"{name}_tracking.png", t, r[: steps + 1, 0], tracking),
    ]
    return {
        "passed": all(row["passed"] for row in rows),
        "description": (
            f"{x0.shape[0]} initial states, {steps} steps, plant {plant_spec!r}, MPC {mpc_solver} on the "
            f"nominal model (warm-started). Passes when |mean L_policy / mean L_mpc - 1| <= "
            f"{max_cost_ratio:g} for c >= {from_cycles} (median_ratio is reported, not gated: one lost "
            f"initial state dominates a mean). Wall time: policy {policy_s:.1f} s, "
            f"MPC {mpc_s:.1f} s. Tracking figure: first initial state."
        ),
        "plant": plant_spec,
        "steps": steps,
        "initial_states": x0.tolist(),
        "mpc_solver": mpc_solver,
        "max_cost_ratio": max_cost_ratio,
        "from_cycles": from_cycles,
        "wall_time_s": {"policy": policy_s, "mpc": mpc_s},
        "trajectories": f"{name}_trajectories.npz",
        "cycles": rows,
        "summary": [
            {
                "c": row["c"],
                "L_policy": row["L_policy_mean"],
                "L_policy_95ci": f"[{row['L_policy_ci'][0]:.4g}, {row['L_policy_ci'][1]:.4g}]",
                "L_mpc": row["L_mpc_mean"],
                "L_mpc_95ci": f"[{row['L_mpc_ci'][0]:.4g}, {row['L_mpc_ci'][1]:.4g}]",
                "ratio": row["ratio"],
                "median_ratio": row["L_policy_median"] / row["L_mpc_median"],
                "mpc_failed": row["mpc_failed_solves"],
                "passed": row["passed"],
            }
            for row in rows
        ],
        "figures": figures,
    }


def check_plants(policy: Policy, plant_specs: list[str], **closed_loop: Any) -> dict[str, Any]:
    """The closed-loop check on each mismatched plant (MPC keeps the nominal model)."""
    sections = {
        spec: check_closed_loop(policy, plant_spec=spec, name=f"plant{k}", **closed_loop)
        for k, spec in enumerate(plant_specs, start=1)
    }
    return {
        "passed": all(s["passed"] for s in sections.values()),
        "description": "Closed loop on plants that differ from the model: "
        + "; ".join(f"plant{k} = {spec!r}" for k, spec in enumerate(plant_specs, start=1))
        + ". Same thresholds as closed_loop.",
        "plants": sections,
        "summary": [{"plant": spec, **row} for spec, s in sections.items() for row in s["summary"]],
        "figures": [fig for s in sections.values() for fig in s["figures"]],
    }
