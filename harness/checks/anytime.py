"""The anytime check: closed loops under a compute budget per control step.

For each budget profile (``constant``, ``random[:low=..,high=..,seed=..]`` with budgets in
ms, or ``trace:FILE`` with one budget in ms per line, repeated if shorter than the run)
three controllers drive the nominal model with the same reference:

- **anytime**: the RMPC policy under :class:`~harness.policies.anytime.AnytimeController`,
  ``k`` cycles per step, as many as fit;
- **fixed**: the same policy at the fixed cycle count ``c`` whose worst-case time
  (the 99th percentile of 200 timed evaluations before the runs) fits the smallest
  budget of the profile;
- **exact MPC**: ipopt at N = the policy's ``N_max``, warm-started with the shifted
  previous solution, with ``max_cpu_time`` set to the step's budget. Budgets are rounded
  down to one of :data:`MPC_LEVELS` geometric levels (a solver is built per level), so
  ipopt never gets more time than the others. When it runs out of time the truncated
  iterate's first control (clipped to the bounds) is applied; how far that is from the
  converged control is measured with an untimed solve.

Passed when, in every profile, (1) the controller's guarantee held in every step that was
not *forced* (a forced step's budget could not hold even the first cycle, which then runs
anyway; they are counted apart): the overrun was at most the step's last cycle plus its
output (``harness.policies.anytime``; a step beyond that is a controller bug, not the platform);
(2) in at least 99% of those steps it was at most the longest cycle, the stricter "one
cycle": it holds when the output took no longer than its estimate (the reserve). The rest
is the platform: in a VM, time the hypervisor takes looks like CPU time to the guest, so it
cannot be told apart; steps the guest OS preempted outside a cycle, wall time more than
10 us beyond the thread's CPU time, are counted apart as ``over_one_cycle_preempted``; and
(3) in at least 99% of the steps it ran at least the fixed policy's ``c`` cycles. 99% is
the standard the fixed policy's worst case is measured to; the raw counts are in the summary.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from harness.checks.base import Check, Context, Section, VerifyError
from harness.policies.anytime import AnytimeController, RecurrentStepper, recurrent_stepper
from harness.policies.base import Policy, PolicyError
from harness.problems import Problem, parse_overrides
from harness.progress import bar
from harness.report import pyplot, save_figure
from harness.simulation import (
    closed_loop_cost,
    model_step,
    reference_values,
    reference_window,
    shift_warm,
    simulate,
)
from harness.solvers import get_solver

DEFAULT_PROFILES = ("constant", "random")
#: budget levels for exact MPC (ipopt's max_cpu_time is fixed when its NLP is built)
MPC_LEVELS = 8
#: repetitions per cycle count when measuring the fixed policy's worst case, and its quantile
CALIBRATION_RUNS = 200
WORST_CASE_QUANTILE = 0.99
#: a step whose wall time exceeds its thread CPU time by more than this was preempted
PREEMPTION_S = 10e-6
#: the share of steps each criterion must hold for: the same 99% as the fixed policy's worst case
PASS_SHARE = 0.99
#: float rounding of perf_counter differences (ulps at hours of uptime), allowed on the exact bound
CLOCK_ROUNDING_S = 1e-9
#: the largest budget per control step [ms] (``--budget-ms``, a profile's): a minute is no real-time control
MAX_BUDGET_MS = 60_000.0


class AnytimeError(PolicyError):
    """A budget profile that cannot be used."""


@contextlib.contextmanager
def collector_paused() -> Iterator[None]:
    """No garbage collection during timed loops: a collection pauses a step for milliseconds.

    Real-time control loops do the same; the collector runs again (and catches up) afterwards.
    """
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


@contextlib.contextmanager
def single_threaded_torch() -> Iterator[None]:
    """Batch-1 latency is single-threaded: a thread pool only adds hand-offs (and contention)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def check_budget_ms(budget_ms: Any) -> None:
    """``--budget-ms`` must be a number in (0, MAX_BUDGET_MS] (NaN and inf are not)."""
    number = isinstance(budget_ms, (int, float)) and not isinstance(budget_ms, bool)
    if not (number and 0 < budget_ms <= MAX_BUDGET_MS):
        raise AnytimeError(f"--budget-ms must be > 0 and <= {MAX_BUDGET_MS:g}, got {budget_ms}")


def budget_profile(spec: str, budget_ms: float, steps: int) -> np.ndarray:
    """Budgets in seconds per step from a profile spec; ``budget_ms`` is the nominal budget. Every
    budget is in (0, MAX_BUDGET_MS] ms, a random profile's seed an integer in 0..2**63-1."""
    kind, _, rest = spec.partition(":")
    if kind == "constant" and not rest:
        budgets_ms = np.full(steps, budget_ms)
    elif kind == "random":
        try:
            given = parse_overrides(rest)
            opts = {k: float(v) for k, v in given.items() if k != "seed"}
        except ValueError as err:
            raise AnytimeError(f"budget profile {spec!r}: {err}") from None
        unknown = set(given) - {"low", "high", "seed"}
        low, high = opts.get("low", budget_ms / 40), opts.get("high", budget_ms)
        if unknown or not 0 < low <= high <= MAX_BUDGET_MS:
            raise AnytimeError(
                f"budget profile {spec!r}: use random:low=MS,high=MS,seed=N with 0 < low <= high <= "
                f"{MAX_BUDGET_MS:g}"
            )
        seed = given.get("seed", "0")
        if not (seed.isascii() and seed.isdigit()) or int(seed) >= 2**63:
            raise AnytimeError(
                f"budget profile {spec!r}: seed must be an integer in 0..2**63-1, got {seed!r}"
            )
        budgets_ms = np.random.default_rng(int(seed)).uniform(low, high, steps)
    elif kind == "trace" and rest:
        try:
            values = [float(v) for v in Path(rest).read_text().split()]
        except OSError as err:
            raise AnytimeError(f"cannot read budget trace {rest}: {err.strerror}") from None
        except ValueError:
            raise AnytimeError(f"budget trace {rest} must hold one number (ms) per line") from None
        if not values or not all(0 < v <= MAX_BUDGET_MS for v in values):
            raise AnytimeError(f"budget trace {rest} needs positive budgets (ms) <= {MAX_BUDGET_MS:g}")
        budgets_ms = np.resize(values, steps)
    else:
        raise AnytimeError(
            f"unknown budget profile {spec!r}; use constant, random[:low=..,high=..,seed=..], trace:FILE"
        )
    return budgets_ms * 1e-3


def worst_case_times(stepper: RecurrentStepper, x0: np.ndarray, ref: np.ndarray, runs: int) -> np.ndarray:
    """Worst case of a full evaluation (start, c cycles, output) for c = 1..len(ref), seconds.

    The :data:`WORST_CASE_QUANTILE` of ``runs`` timings: the maximum on a shared machine is
    the scheduler's time slice (milliseconds), which says nothing about the policy.
    """
    times = np.zeros((len(ref), runs))
    for c in range(1, len(ref) + 1):
        for j in range(runs):
            t0 = time.perf_counter()
            stepper.start(x0)
            for i in range(c):
                stepper.cycle(ref[i])
            stepper.output()
            times[c - 1, j] = time.perf_counter() - t0
    return np.quantile(times, WORST_CASE_QUANTILE, axis=1)


@dataclasses.dataclass
class Run:
    """One controller's closed loop: controls, time per step, cycles per step, misses, L."""

    u: np.ndarray
    elapsed_s: np.ndarray
    cycles: np.ndarray
    missed: np.ndarray
    cost: float


class _Timed:
    """A controller for one state from ``control(k, x, ref) -> (u, elapsed_s, cycles)``, recording both."""

    def __init__(self, control: Callable[[int, np.ndarray, np.ndarray], tuple[np.ndarray, float, int]]):
        self.fn, self.elapsed, self.cycles = control, [], []

    def control(self, k: int, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        u, took, c = self.fn(k, x[0], ref[0])
        self.elapsed.append(took)
        self.cycles.append(c)
        return np.asarray(u, dtype=float)[None]


def _closed_loop(problem: Problem, x0, r: np.ndarray, steps: int, horizon: int, control) -> Run:
    """Drive the nominal model; ``control(k, x, ref) -> (u, elapsed_s, cycles)``, ``r`` time-indexed."""
    timed = _Timed(control)
    run = simulate(timed, model_step(problem), x0, r, steps, horizon)
    cost = float(closed_loop_cost(problem, run.x, run.u, r)[0])
    return Run(run.u[0], np.array(timed.elapsed), np.array(timed.cycles), np.zeros(steps, bool), cost)


def _mpc_levels(budgets_s: np.ndarray) -> np.ndarray:
    lo, hi = budgets_s.min(), budgets_s.max()
    return np.geomspace(lo, hi, MPC_LEVELS) if hi > lo else np.array([lo])


def run_profile(
    stepper: RecurrentStepper,
    problem: Problem,
    x0: np.ndarray,
    r: np.ndarray,
    budgets_s: np.ndarray,
    worst_s: np.ndarray,
) -> dict[str, Any]:
    """The three controllers under one budget profile from one initial state (``r`` time-indexed)."""
    steps, n_max = len(budgets_s), stepper.max_cycles
    ctrl = AnytimeController(stepper)
    ctrl.warm_up(x0, reference_window(r, 0, n_max))
    records, cpu = [], []

    def anytime(k, x, ref):
        cpu0 = time.thread_time()
        u, rec = ctrl.control(x, ref, budgets_s[k])
        cpu.append(time.thread_time() - cpu0)
        records.append(rec)
        return u, rec.elapsed_s, rec.cycles

    any_run = _closed_loop(problem, x0, r, steps, n_max, anytime)
    any_run.missed = np.array([r.missed for r in records])
    overrun = np.array([r.overrun_s for r in records])
    longest = np.array([r.longest_cycle_s for r in records])
    forced = np.array([r.forced for r in records])
    bound = np.array([np.inf if r.bound_s is None else r.bound_s for r in records])
    # wall time well beyond this thread's CPU time: the OS ran something else meanwhile
    preempted = any_run.elapsed_s - np.array(cpu) > PREEMPTION_S
    broken = (overrun > longest) & ~forced

    fits = np.nonzero(worst_s <= budgets_s.min())[0]
    c_fixed = int(fits[-1] + 1) if fits.size else 1

    def fixed(k, x, ref):
        t0 = time.perf_counter()
        stepper.start(x)
        for i in range(c_fixed):
            stepper.cycle(ref[i])
        u = stepper.output()
        return u, time.perf_counter() - t0, c_fixed

    fixed_run = _closed_loop(problem, x0, r, steps, n_max, fixed)
    fixed_run.missed = fixed_run.elapsed_s > budgets_s

    levels = _mpc_levels(budgets_s)
    # a time budget bounds one solve: no multistart at the budgeted levels
    solvers = {i: get_solver("ipopt", problem, {"max_cpu_time": float(t)}, None)
               for i, t in enumerate(levels)}  # fmt: skip
    exact = get_solver("ipopt", problem)
    state: dict[str, Any] = {"warm": None, "timeouts": 0, "gap": []}

    def mpc(k, x, ref):
        level = max(0, int(np.searchsorted(levels, budgets_s[k], side="right")) - 1)
        sol = solvers[level].solve(x, ref, n_max, warm=state["warm"])
        if not sol.success:
            state["timeouts"] += "CpuTime" in sol.status
            converged = exact.solve(x, ref, n_max, warm=state["warm"])
            state["gap"].append(float(np.max(np.abs(sol.u[0] - converged.u[0]))))
        state["warm"] = shift_warm(sol)
        return sol.u[0], sol.solve_time_s, n_max

    mpc_run = _closed_loop(problem, x0, r, steps, n_max, mpc)
    mpc_run.missed = mpc_run.elapsed_s > budgets_s
    return {
        "steps": steps,
        "budget_ms": (budgets_s * 1e3).tolist(),
        "anytime": {
            "k": any_run.cycles.tolist(),
            "k_mean": float(any_run.cycles.mean()),
            "steps_k_at_least_fixed": int(np.sum(any_run.cycles >= c_fixed)),
            "k_min": int(any_run.cycles.min()),
            "L": any_run.cost,
            "deadline_misses": int(any_run.missed.sum()),
            "elapsed_us": (any_run.elapsed_s * 1e6).round(2).tolist(),
            "max_overrun_us": float(overrun.max() * 1e6),
            "over_one_cycle": int(np.sum(broken & ~preempted)),
            "over_one_cycle_preempted": int(np.sum(broken & preempted)),
            "over_cycle_and_output": int(np.sum(overrun > bound + CLOCK_ROUNDING_S)),
            "forced": int(forced.sum()),
            "preempted": int(preempted.sum()),
        },
        "fixed": {
            "c": c_fixed,
            "worst_case_us": float(worst_s[c_fixed - 1] * 1e6),
            "fits_smallest_budget": bool(fits.size),
            "L": fixed_run.cost,
            "deadline_misses": int(fixed_run.missed.sum()),
        },
        "mpc": {
            "solver": "ipopt",
            "N": n_max,
            "max_cpu_time_levels_ms": (levels * 1e3).tolist(),
            "L": mpc_run.cost,
            "timeouts": int(state["timeouts"]),
            "not_converged": len(state["gap"]),
            "deadline_misses": int(mpc_run.missed.sum()),
            "applied_when_not_converged": "the truncated iterate's first control, clipped to the bounds",
            "applied_gap_to_converged_max": max(state["gap"], default=0.0),
            "applied_gap_to_converged_mean": float(np.mean(state["gap"])) if state["gap"] else 0.0,
            "median_solve_us": float(np.median(mpc_run.elapsed_s) * 1e6),
        },
    }


def plot_cycles(path: Path, results: dict[str, dict[str, Any]]) -> str:
    """k per step for every profile (the paper's figure of maximum recurrent cycles), with the budget."""
    plt = pyplot()

    fig, axes = plt.subplots(len(results), 1, figsize=(8, 2.6 * len(results)), sharex=True, squeeze=False)
    for ax, (name, res) in zip(axes[:, 0], results.items(), strict=True):
        ax.step(range(res["steps"]), res["anytime"]["k"], where="post", label="anytime k")
        ax.axhline(res["fixed"]["c"], color="C1", ls="--", label=f"fixed c = {res['fixed']['c']}")
        ax.set_ylabel("cycles")
        ax.set_ylim(0, max(res["anytime"]["k"]) + 1)
        twin = ax.twinx()
        twin.plot(res["budget_ms"], color="C2", alpha=0.4, lw=0.8)
        twin.set_ylabel("budget [ms]", color="C2")
        ax.set_title(f"profile {name}", fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
    axes[-1, 0].set_xlabel("control step")
    fig.tight_layout()
    return save_figure(fig, path, 120)


def anytime_section(
    policy: Policy,
    problem: Problem,
    x0: np.ndarray,
    reference: Callable[[np.ndarray], np.ndarray],
    steps: int,
    budget_ms: float,
    profiles: list[str] | None,
    progress: bool = False,
    max_initial_states: int = 1,
    backend: str = "auto",
) -> Section:
    """The anytime section (see the module doc), from the first ``max_initial_states`` of ``x0``."""
    check_budget_ms(budget_ms)
    specs = list(profiles or DEFAULT_PROFILES)
    budgets = {spec: budget_profile(spec, budget_ms, steps) for spec in specs}  # refuse bad specs first
    stepper = recurrent_stepper(policy, backend)
    starts = np.atleast_2d(np.asarray(x0, dtype=float))[:max_initial_states]
    r = reference_values(reference, problem.dt, steps + stepper.max_cycles + 1)
    with collector_paused(), single_threaded_torch():
        worst = worst_case_times(
            stepper, starts[0], reference_window(r, 0, stepper.max_cycles), CALIBRATION_RUNS
        )
    results: dict[str, dict[str, Any]] = {}
    rows = []
    for spec in bar(specs, desc="anytime profiles", progress=progress):
        with collector_paused(), single_threaded_torch():
            runs = [run_profile(stepper, problem, s, r, budgets[spec], worst) for s in starts]
        # the first state's run, with every state's beside it (a copy: runs[0] must not hold itself)
        res = {**runs[0], "initial_states": runs} if len(runs) > 1 else runs[0]
        results[spec] = res
        a, f, m = res["anytime"], res["fixed"], res["mpc"]
        total = steps * len(runs)
        unforced = total - sum(run["anytime"]["forced"] for run in runs)
        over = sum(run["anytime"]["over_one_cycle"] for run in runs)
        beyond = sum(run["anytime"]["over_cycle_and_output"] for run in runs)
        reached = sum(run["anytime"]["steps_k_at_least_fixed"] for run in runs)
        rows.append(
            {
                "profile": spec,
                "k mean": round(a["k_mean"], 2),
                "k min": a["k_min"],
                "fixed c": f["c"],
                "L anytime": round(a["L"], 4),
                "L fixed": round(f["L"], 4),
                "L ipopt": round(m["L"], 4),
                "misses anytime/fixed/ipopt": "/".join(str(d["deadline_misses"]) for d in (a, f, m)),
                "ipopt timeouts": m["timeouts"],
                "forced": sum(run["anytime"]["forced"] for run in runs),
                "preempted": sum(run["anytime"]["preempted"] for run in runs),
                "steps over cycle+output": f"{beyond}/{unforced}",
                "steps over 1 cycle": f"{over}/{unforced}",
                "steps k >= fixed c": f"{reached}/{total}",
                "overrun <= cycle+output": beyond == 0,
                "overrun <= 1 cycle": over <= (1 - PASS_SHARE) * unforced,
                "k >= fixed c": reached >= PASS_SHARE * total,
            }
        )
    return Section(
        passed=all(
            row["overrun <= cycle+output"] and row["overrun <= 1 cycle"] and row["k >= fixed c"]
            for row in rows
        ),
        summary=rows,
        details={
            "backend": type(stepper).__name__,
            "budget_ms": budget_ms,
            "worst_case_us_per_cycles": (worst * 1e6).round(2).tolist(),
            "profiles": results,
        },
    )


class AnytimeCheck(Check):
    """Only on request (``--checks anytime``): it needs a recurrent policy and ``--budget-ms``."""

    name = "anytime"
    needs = frozenset({"closed_loop", "timing"})

    def validate(self, ctx: Context) -> None:
        s = ctx.settings
        if s.budget_ms is None:
            raise VerifyError("--checks anytime needs --budget-ms (the compute budget per step)")
        try:
            check_budget_ms(s.budget_ms)
            for spec in s.budget_profiles or DEFAULT_PROFILES:
                budget_profile(spec, s.budget_ms, s.steps)
            recurrent_stepper(ctx.policy, "torch")  # refuses a policy that is not recurrent
        except PolicyError as err:
            raise VerifyError(str(err)) from None

    def run(self, ctx: Context) -> Section:
        s = ctx.settings
        return anytime_section(
            ctx.policy,
            ctx.problem,
            ctx.x0,
            ctx.reference,
            s.steps,
            s.budget_ms,
            s.budget_profiles,
            ctx.progress,
        )

    def figures(self, section: Section, ctx: Context) -> list[str]:
        return [plot_cycles(ctx.out / "anytime_cycles.png", section.details["profiles"])]

    def describe(self, section: Section, ctx: Context) -> str:
        return (
            f"Budget {section.details['budget_ms']:g} ms per step: the anytime controller, the fixed cycle "
            "count whose 99% worst case fits the smallest budget, and ipopt with max_cpu_time = the budget. "
            "Passes when no unforced step overran by more than its last cycle plus its output (the "
            f"controller's guarantee), in {PASS_SHARE:.0%} of them by at most one cycle, and in "
            f"{PASS_SHARE:.0%} of the steps k >= the fixed c."
        )
