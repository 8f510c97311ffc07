"""The one closed-loop simulator: a plant, a controller, a reference, a driver.

Conventions, written down once: arrays of references are indexed by time, row ``i`` is
``r_i``, the reference of ``x_i`` (``r_0`` belongs to the initial state and is never
tracked). At step ``k`` the controller sees the window ``r_{k+1..k+L}`` and the plant moves
``x_k`` to ``x_{k+1}``. A receding-horizon loop uses the same ``L`` at every step; the
shrinking-horizon rollout of an N-step problem uses ``L = N - k``. A warm-started MPC gets
its previous solution shifted by one step (the last control repeated).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from functools import lru_cache
from typing import Any, NamedTuple, Protocol

import numpy as np

from harness.ops import numpy_ops
from harness.parallel import cached_solver
from harness.plants import Plant, parse_plant
from harness.policies.base import ask
from harness.problems import Problem, get_problem
from harness.solvers import Solution, Solver

Step = Callable[[np.ndarray, np.ndarray], np.ndarray]


def reference_values(reference: Callable[[np.ndarray], np.ndarray], dt: float, count: int) -> np.ndarray:
    """``r(t_i)`` for i = 0..count-1 as ``(count, n_r)``, ``t_i = i dt`` (row i is the reference of x_i)."""
    r = np.asarray(reference(np.arange(count) * dt), dtype=float)
    return r.reshape(count, -1)


def from_first(ref: np.ndarray) -> np.ndarray:
    """Time-indexed references from a dataset's ``r_1..r_N`` ``(S, N, n_r)``: a NaN row for ``r_0``."""
    return np.concatenate([np.full_like(ref[:, :1], np.nan), ref], axis=1)


def reference_window(r: np.ndarray, k: int, length: int) -> np.ndarray:
    """``r_{k+1..k+length}``: what a controller sees at step k (``r`` time-indexed, axis -2)."""
    return r[..., k + 1 : k + 1 + length, :]


def shift_warm(sol: Solution) -> Solution:
    """The warm start for the next step: the solution one step on, its last control repeated."""
    return dataclasses.replace(sol, u=np.concatenate([sol.u[1:], sol.u[-1:]]))


class Controller(Protocol):
    """``control(k, x (K, n_x), ref (K, L, n_r)) -> u (K, n_u)`` at step k."""

    def control(self, k: int, x: np.ndarray, ref: np.ndarray) -> np.ndarray: ...


class PolicyController:
    """A policy at as many cycles as the window is long: ``pi^L(x_k, r_{k+1..k+L})``.

    A state that is no longer finite (a NaN answer earlier, or a divergence) gets NaN controls
    without asking the policy, so one lost trajectory fails its check instead of the run.
    """

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def control(self, k: int, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        ok = np.all(np.isfinite(x), axis=-1) & np.all(np.isfinite(ref), axis=(-2, -1))
        if ok.all():
            return self._last_column(x, ref)
        u = np.full((x.shape[0], self.policy.problem.n_u), np.nan)
        if ok.any():
            u[ok] = self._last_column(x[ok], ref[ok])
        return u

    def _last_column(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """``pi^L``: a column-selective policy (exact MPC) is asked for that column only."""
        c = ref.shape[1]
        return ask(self.policy, x, ref, [c])[:, c - 1]


def policy_controller(policy: Any) -> Controller:
    """The closed-loop controller of a policy: its own (a stateful one, such as the safety layer's)
    or :class:`PolicyController`."""
    own = getattr(policy, "controller", None)
    return own() if callable(own) else PolicyController(policy)


class MPCController:
    """Exact MPC at ``N = L`` for one state, warm-started with its shifted previous solution.

    A solve that is not certified optimal has its last iterate applied (as a real controller
    would) and is counted in ``failures``; for a real-time solver (``exact = False``: one
    iteration per step by design) a failure is a step its own solver reported failed.
    """

    def __init__(self, solver: Solver) -> None:
        self.solver = solver
        self.warm: Solution | None = None
        self.failures = 0
        self.solutions: list[Solution] = []

    def control(self, k: int, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        sol = self.solver.solve(x[0], ref[0], ref.shape[1], warm=self.warm)
        self.failures += not (sol.certified if getattr(self.solver, "exact", True) else sol.success)
        self.solutions.append(sol)
        self.warm = shift_warm(sol)
        return sol.u[:1]


@dataclasses.dataclass
class Trajectory:
    """States ``x (K, steps+1, n_x)`` and applied controls ``u (K, steps, n_u)``."""

    x: np.ndarray
    u: np.ndarray


def simulate(
    controller: Controller,
    step: Step,
    x0: np.ndarray,
    r: np.ndarray,
    steps: int,
    horizon: int | Callable[[int], int],
) -> Trajectory:
    """Drive ``step`` (a plant's, or the model's) for ``steps`` steps from every row of ``x0``.

    ``r`` is time-indexed, shared ``(R, n_r)`` or per state ``(K, R, n_r)``; ``horizon`` is the
    window length, fixed or a function of the step (``lambda k: N - k`` shrinks it).
    """
    x = np.atleast_2d(np.asarray(x0, dtype=float))
    r = np.asarray(r, dtype=float)
    r = np.broadcast_to(r, (x.shape[0], *r.shape[-2:])) if r.ndim == 2 else r
    length = horizon if callable(horizon) else (lambda k: horizon)
    xs, us = [x], []
    for k in range(steps):
        u = np.asarray(controller.control(k, xs[-1], reference_window(r, k, length(k))), dtype=float)
        us.append(u)
        xs.append(step(xs[-1], u))
    return Trajectory(np.stack(xs, axis=1), np.stack(us, axis=1))


def model_step(problem: Problem) -> Step:
    """The problem's own discrete step (the nominal plant)."""
    return lambda x, u: problem.step(x, u, numpy_ops)


def closed_loop_cost(problem: Problem, x: np.ndarray, u: np.ndarray, r: np.ndarray) -> np.ndarray:
    """``L = sum_{i=1..T} l(x_i, r_i, u_{i-1})`` per trajectory: ``x (K, T+1, n_x)``, ``u (K, T, n_u)``."""
    steps = u.shape[1]
    return problem.utility(x[:, 1:], r[..., 1 : steps + 1, :], u, numpy_ops).sum(axis=-1)


def shrinking_horizon_rollout(policy: Any, x0: np.ndarray, ref: np.ndarray, horizon: int) -> np.ndarray:
    """Controls ``(S, N, n_u)`` of ``u_{i-1} = pi^{N-i+1}(x_{i-1}, r_{i..N})`` on the model.

    ``ref`` is a dataset's ``r_1..`` ``(S, >=N, n_r)``: the rollout an optimal recurrent policy
    produces if it learned the principle of optimality.
    """
    run = simulate(
        policy_controller(policy),
        model_step(policy.problem),
        x0,
        from_first(ref),
        horizon,
        lambda k: horizon - k,
    )
    return run.u


@lru_cache(maxsize=16)
def _cached_plant(problem_spec: str, plant_spec: str) -> Plant:
    """One plant per process and spec: an RK4 plant compiles its CasADi step once, not per task."""
    return parse_plant(plant_spec, get_problem(json.loads(problem_spec)))


class MPCRun(NamedTuple):
    """One exact-MPC closed loop: states ``(steps+1, n_x)``, controls ``(steps, n_u)``, the steps
    not certified optimal, and each step's certificate verdict."""

    x: np.ndarray
    u: np.ndarray
    failures: int
    verdicts: list[str]
    seconds: float


def mpc_closed_loop(
    problem_spec: dict[str, Any],
    plant_spec: str,
    solver: str,
    options: dict[str, Any],
    x0: np.ndarray,
    r: np.ndarray,
    steps: int,
    horizon: int,
) -> MPCRun:
    """Exact MPC at ``N = horizon`` from one state (a task for a worker)."""
    start = time.perf_counter()
    plant = _cached_plant(json.dumps(problem_spec, sort_keys=True), plant_spec)
    mpc = MPCController(cached_solver(problem_spec, solver, options))
    run = simulate(mpc, plant.step, x0, r, steps, horizon)
    verdicts = [s.certificate.verdict if s.certificate is not None else "uncertified" for s in mpc.solutions]
    return MPCRun(run.x[0], run.u[0], mpc.failures, verdicts, time.perf_counter() - start)
