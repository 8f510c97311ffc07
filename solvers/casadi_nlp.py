"""Exact N-step MPC through CasADi's ``nlpsol`` (ipopt, bonmin, fatrop, sqpmethod).

The NLP is multiple shooting over ``w = [u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N]`` with
``p = [x0, r_1..r_N]``, built once per horizon in SX from the problem's own
``step`` and ``utility``. That stage-wise ordering is what fatrop's structure
detection needs, and it gives every plugin the same problem.
"""

from __future__ import annotations

import functools
import re
import time
from typing import Any

import casadi
import numpy as np
from harness.solvers.base import Solution, SolverError
from harness.solvers.buffered import Buffered
from harness.solvers.certificate import primal_scale, relative_excess
from harness.solvers.options import parse_option_value
from harness.solvers.starts import fit

from harness.problems import Problem
from harness.silence import captured_stdout

_QUIET_QP = {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False}

#: Defaults per plugin: quiet, and controls that never leave their bounds.
PLUGIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "ipopt": {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.bound_relax_factor": 0.0,
        "ipopt.tol": 1e-10,
    },
    "bonmin": {
        "bonmin.print_level": 0,
        "bonmin.bb_log_level": 0,
        "bonmin.nlp_log_level": 0,
        "bonmin.bound_relax_factor": 0.0,
    },
    # fatrop has no bound_relax_factor option: its NLP's bounds are narrowed instead (FATROP_RELAX).
    "fatrop": {"structure_detection": "auto", "fatrop.print_level": 0, "fatrop.tol": 1e-10},
    "sqpmethod": {
        "convexify_strategy": "eigen-reflect",
        "qpsol": "qrqp",
        "qpsol_options": _QUIET_QP,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "tol_pr": 1e-9,
        "tol_du": 1e-9,
        "max_iter": 200,
    },
}
#: fatrop widens every finite inequality bound ``b`` by this times ``max(1, |b|)`` (ipopt's default
#: ``bound_relax_factor``, fixed in fatrop): its NLP gets the bounds narrowed by as much, so it
#: solves within the problem's own. Clipping its iterate instead would move saturated controls
#: (8e-7 N on the cart-pole's 80 N) and, re-rolled through an unstable model, cost the returned
#: controls their stationarity.
FATROP_RELAX = 1e-8
#: nlpsol options common to every plugin (passed at the top level, never prefixed).
_GENERIC_OPTIONS = {"print_time", "expand", "error_on_fail", "verbose", "bound_consistency"}


class BufferedNLP(Buffered):
    """An ``nlpsol`` evaluated in place: a dataset solve spends ~10% of its call converting to DM.

    The statistics of a call are the buffer's own (``fn.stats()`` describes ``fn``'s calls only).
    """

    def __init__(self, fn: casadi.Function) -> None:
        super().__init__(fn)
        self.names = fn.name_in()
        # the multiplier guesses keep nlpsol's defaults (0), as a call without them does
        self.defaults = [np.full(arr.shape, fn.default_in(i)) for i, arr in enumerate(self.args)]

    def solve(self, **values: np.ndarray) -> np.ndarray:
        """The primal solution ``x`` for the inputs named as ``nlpsol`` names them."""
        return self(*(values.get(name, d) for name, d in zip(self.names, self.defaults, strict=True)))[0]

    def stats(self) -> dict[str, Any]:
        return self._buffer.stats()


def plugin_key(plugin: str, key: str) -> str:
    """The nlpsol option a user's key sets: bare plugin options get a prefix (``tol`` -> ``ipopt.tol``)."""
    if plugin != "sqpmethod" and "." not in key and key not in _top_level(plugin):
        return f"{plugin}.{key}"
    return key


@functools.cache
def _top_level(plugin: str) -> frozenset[str]:
    return frozenset(casadi.nlpsol_options(plugin)) | _GENERIC_OPTIONS


def plugin_options(plugin: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """Defaults merged with user options (keys as :func:`plugin_key` reads them)."""
    opts: dict[str, Any] = {"print_time": False, **PLUGIN_DEFAULTS[plugin]}
    for key, value in overrides.items():
        opts[plugin_key(plugin, key)] = parse_option_value(value) if isinstance(value, str) else value
    return opts


class CasadiSolver:
    """One nlpsol plugin for one problem; NLPs are cached per horizon."""

    #: solves to convergence (a dataset may be built with it; an RTI step may not)
    exact = True

    def __init__(self, problem: Problem, plugin: str, options: dict[str, Any] | None = None) -> None:
        if plugin not in PLUGIN_DEFAULTS:
            raise SolverError(f"unknown CasADi plugin {plugin!r}")
        self.problem = problem
        self.name = plugin
        self.user_options = dict(options or {})
        # the problem's own defaults (Problem.solver_options) first, the user's options win
        self.options = plugin_options(plugin, {**problem.solver_options.get(plugin, {}), **self.user_options})
        self._nlps: dict[int, tuple[casadi.Function, dict[str, np.ndarray]]] = {}
        self._buffered: dict[int, BufferedNLP] = {}
        self._rollouts: dict[int, Buffered] = {}
        # Fail now, not mid-dataset, on a bad option (fatrop only checks them when called); at the
        # middle of the x0 box, a state the problem declares valid (x = 0 can be singular: chain)
        self.solve((problem.x0_low + problem.x0_high) / 2, np.zeros((1, problem.n_r)), 1)

    def _nlp(self, horizon: int) -> tuple[casadi.Function, dict[str, np.ndarray]]:
        if horizon in self._nlps:
            return self._nlps[horizon]
        pb = self.problem
        nx, nu, nr, nh = pb.n_x, pb.n_u, pb.n_r, pb.n_h
        p = casadi.SX.sym("p", nx + horizon * nr)
        x_k, cost, w, g = p[:nx], 0, [], []
        bounds: dict[str, list[float]] = {"lbx": [], "ubx": [], "lbg": [], "ubg": []}
        equality: list[bool] = []
        for k in range(horizon):
            u_k = casadi.SX.sym(f"u{k}", nu)
            x_next = pb.casadi_step(x_k, u_k)
            cost += pb.casadi_utility(x_next, p[nx + k * nr : nx + (k + 1) * nr], u_k)
            x_k = casadi.SX.sym(f"x{k + 1}", nx)
            w += [u_k, x_k]
            g.append(x_k - x_next)
            bounds["lbg"] += [0.0] * nx
            bounds["ubg"] += [0.0] * nx
            equality += [True] * nx
            if nh:  # h(x_{k+1}, u_k) <= 0 on the predicted state: stage k's variables alone
                g.append(pb.casadi_constraints(x_next, u_k))
                bounds["lbg"] += [-np.inf] * nh
                bounds["ubg"] += [0.0] * nh
                equality += [False] * nh
            bounds["lbx"] += [*pb.u_min, *[-np.inf] * nx]
            bounds["ubx"] += [*pb.u_max, *[np.inf] * nx]
        cost += pb.casadi_terminal(x_k, p[nx + (horizon - 1) * nr :])
        opts = dict(self.options)
        if self.name == "fatrop":
            opts["equality"] = equality
        try:
            fn = casadi.nlpsol(
                f"{self.name}_N{horizon}",
                self.name,
                {"x": casadi.vertcat(*w), "p": p, "f": cost, "g": casadi.vertcat(*g)},
                opts,
            )
        except RuntimeError as err:
            raise SolverError(f"{self.name}: bad options {self.user_options}: {_last_line(err)}") from None
        arrays = {k: np.array(v) for k, v in bounds.items()}
        if self.name == "fatrop":
            for low, high in (("lbx", "ubx"), ("lbg", "ubg")):
                arrays[low], arrays[high] = narrowed(arrays[low], arrays[high], FATROP_RELAX)
        self._nlps[horizon] = (fn, arrays)
        self._buffered[horizon] = BufferedNLP(fn)
        return self._nlps[horizon]

    def rollout(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States ``x_0..x_N`` of ``u`` from ``x0``: the problem's step, evaluated by CasADi.

        The same single-source ``step`` as ``Problem.rollout`` (they agree to 1e-12), but one
        compiled call evaluated in place instead of N numpy steps: dataset builds spend their
        time in the solver.
        """
        horizon = u.shape[0]
        if horizon not in self._rollouts:
            self._rollouts[horizon] = Buffered(self.problem.casadi_step.mapaccum("rollout", horizon))
        (x,) = self._rollouts[horizon](x0, u)
        return np.vstack([x0[None, :], x])

    def initial_guess(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Stack controls and their model rollout into ``w`` (a feasible start)."""
        return np.hstack([u, self.rollout(x0, u)[1:]]).reshape(-1)

    def solve(self, x0: np.ndarray, ref: np.ndarray, horizon: int, warm: Solution | None = None) -> Solution:
        pb = self.problem
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise SolverError(f"horizon must be an integer >= 1, got {horizon!r}")
        horizon = int(horizon)
        x0, ref = pb.check_point(x0, ref, horizon)
        _, bounds = self._nlp(horizon)
        fn = self._buffered[horizon]
        u_guess = np.zeros((horizon, pb.n_u)) if warm is None else fit(warm.u, horizon)
        w0 = self.initial_guess(x0, np.clip(u_guess, pb.u_min, pb.u_max))
        args = {
            "x0": w0,
            "p": np.concatenate([x0, ref[:horizon].reshape(-1)]),
            **bounds,
        }
        try:
            if self.name == "bonmin":
                with captured_stdout() as printed:
                    start = time.perf_counter()
                    w = fn.solve(**args)
                    elapsed = time.perf_counter() - start
                iterations = _bonmin_iterations(printed[0])
            else:
                start = time.perf_counter()
                w = fn.solve(**args)
                elapsed = time.perf_counter() - start
                iterations = None
        except RuntimeError as err:
            raise SolverError(f"{self.name}: {_last_line(err)}") from None
        try:
            stats = fn.stats()
        except RuntimeError:  # sqpmethod leaves a null status when its convexification fails
            raise SolverError(
                f"{self.name} stopped without a status (sqpmethod does when its Hessian convexification "
                "fails: try convexify_strategy=none or a larger max_iter_eig)"
            ) from None
        w = w.reshape(horizon, pb.n_u + pb.n_x)
        u_raw = w[:, : pb.n_u]
        u = np.clip(u_raw, pb.u_min, pb.u_max)
        violation = relative_excess(u_raw, u)
        x = self.rollout(x0, u)
        defect = relative_excess(w[:, pb.n_u :], x[1:])
        return Solution(
            u=u,
            x=x,
            cost=float(np.sum(pb.trajectory_cost(x, u, ref[:horizon]))),
            status=str(stats.get("return_status", "unknown")),
            success=bool(stats.get("success", False)),
            iterations=int(stats.get("iter_count", -1) if iterations is None else iterations),
            solve_time_s=elapsed,
            solver=self.name,
            bound_violation=violation,
            defect=defect,
        )


def narrowed(low: np.ndarray, high: np.ndarray, relax: float) -> tuple[np.ndarray, np.ndarray]:
    """``[low, high]`` with each end moved inward by ``relax * max(1, |end|)`` (an infinite end stays
    infinite; an interval narrower than both moves, such as an equality, stays as it is): what a
    solver that widens every bound by as much needs to solve within ``[low, high]``."""
    up, down = (relax * primal_scale(np.where(np.isfinite(end), end, 0.0)) for end in (low, high))
    keep = high - low < up + down
    return np.where(keep, low, low + up), np.where(keep, high, high - down)


def _bonmin_iterations(printed: str) -> int:
    """Iterations from bonmin's ``NLP0014I ... OPT <obj> <it> <time>`` line (-1 if absent)."""
    found = re.findall(r"NLP0014I\s+\d+\s+\S+\s+\S+\s+(\d+)", printed)
    return int(found[-1]) if found else -1


def _last_line(err: Exception) -> str:
    """CasADi errors carry a stack of context lines; the last one says what went wrong."""
    return str(err).strip().splitlines()[-1]
