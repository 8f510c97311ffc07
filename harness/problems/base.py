"""The optimal control problem contract shared by solvers, training and checks.

A problem is a discrete-time system ``x_{i+1} = step(x_i, u_i)`` with a stage
cost ``utility(x_i, r_i, u_{i-1})`` (the paper's ``l``), both written once
against an :class:`~harness.ops.Ops` namespace; optionally path constraints
``constraints(x_i, u_{i-1}) <= 0`` (i = 1..N, hard in every exact solver) and a terminal
cost ``terminal_cost(x_N, r_N)``. A continuous-time model gives ``derivative(x, u)``
instead of ``step`` (:class:`ContinuousTimeProblem`), and ``step`` is its integration
over one sampling period. Everything else here (rollouts, costs, constraint values, the
CasADi functions) is derived from those methods, so solvers, training, the simulator
and the checks all use one definition.

The N-step problem is ``min sum_{i=1..N} l(x_i, r_i, u_{i-1}) + V_f(x_N, r_N)`` subject
to ``u_min <= u_i <= u_max`` and ``h(x_i, u_{i-1}) <= 0``.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from functools import cached_property
from typing import Any

import casadi
import numpy as np

from harness.errors import HarnessError
from harness.ops import Ops, casadi_ops, numpy_ops


class ProblemError(HarnessError):
    """A problem spec, parameter or input that cannot be used."""


@dataclasses.dataclass(frozen=True)
class Params:
    """Base for a problem's parameters; subclasses are frozen dataclasses."""

    def replace(self, **overrides: Any) -> Params:
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ProblemError(
                f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}"
            )
        try:
            values = {k: float(v) for k, v in overrides.items()}
        except (TypeError, ValueError) as err:
            raise ProblemError(f"parameter values must be numbers: {err}") from None
        bad = sorted(k for k, v in values.items() if not math.isfinite(v))
        if bad:
            raise ProblemError(f"parameter values must be finite, got {', '.join(bad)} = {values[bad[0]]}")
        return dataclasses.replace(self, **values)

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


class Problem(ABC):
    """A finite-horizon tracking problem ``min sum_i l(x_i, r_i, u_{i-1}) + V_f(x_N, r_N)``."""

    name: str
    n_x: int
    n_u: int
    n_r: int = 1
    state_names: tuple[str, ...]
    #: physical units of the states, controls and references ("" for dimensionless)
    state_units: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()
    control_units: tuple[str, ...] = ()
    reference_names: tuple[str, ...] = ()
    #: one name per path constraint ``h_j(x_i, u_{i-1}) <= 0`` (empty: no path constraints)
    constraint_names: tuple[str, ...] = ()
    #: default (and largest trained) horizon
    N_max: int = 15
    #: the default sampler file in ``harness/samplers/`` (None: the built-in sine default)
    sampler_file: str | None = None
    #: the default closed-loop reference ``r(t)`` (``harness verify --reference``)
    closed_loop_reference: str = "sine:amplitude=1,period=5"
    #: where the definition comes from (paper, repository file, book)
    source: str = ""
    #: parameter changes of the default mismatched plant (``--checks plant``), e.g. a heavier
    #: vehicle on a slipperier road; None: only a finer integration, if the model has one
    plant_perturbation: dict[str, float] | None = None
    #: solver options this problem needs by default, per solver name (the user's options win);
    #: e.g. sqpmethod without Hessian convexification where CasADi's eigen-reflect fails
    solver_options: dict[str, dict[str, Any]] = {}
    #: Box the default sampler draws ``x0`` from; also used to normalise inputs.
    x0_low: np.ndarray
    x0_high: np.ndarray
    #: Range references are expected to span (input normalisation).
    ref_low: float = -2.0
    ref_high: float = 2.0

    #: the parameter dataclass: ``Problem()`` is the problem at its defaults
    params_type: type[Params] = Params

    def __init__(self, params: Params | None = None) -> None:
        self.params = params if params is not None else self.params_type()

    # -- the single source of truth -------------------------------------------------
    @abstractmethod
    def step(self, x: Any, u: Any, ops: Ops) -> Any:
        """Next state ``x_{i+1} = f(x_i, u_i)``."""

    @abstractmethod
    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        """Stage cost ``l(x_i, r_i, u_{i-1})`` of reaching ``x_next`` with control ``u``."""

    def constraints(self, x_next: Any, u: Any, ops: Ops) -> Any:
        """Path constraints ``h(x_i, u_{i-1})``, ``len(constraint_names)`` values, feasible when <= 0.

        Only called when :attr:`constraint_names` is not empty; return ``ops.join([...])``.
        """
        raise NotImplementedError(f"{self.name} declares constraints but does not define them")

    def terminal_cost(self, x_last: Any, r_last: Any, ops: Ops) -> Any:
        """Terminal cost ``V_f(x_N, r_N)``; problems that have none leave this alone."""
        return None

    @property
    def n_h(self) -> int:
        return len(self.constraint_names)

    @property
    def has_terminal_cost(self) -> bool:
        return type(self).terminal_cost is not Problem.terminal_cost

    @property
    def dt(self) -> float:
        """Sampling period in seconds: the ``dt`` parameter, unless a problem says otherwise."""
        return self.params.dt

    @property
    @abstractmethod
    def u_max(self) -> np.ndarray:
        """Upper control bound, shape ``(n_u,)``."""

    @property
    def u_min(self) -> np.ndarray:
        """Lower control bound, shape ``(n_u,)``; ``-u_max`` unless a problem says otherwise."""
        return -self.u_max

    # -- derived ----------------------------------------------------------------------
    def with_params(self, **overrides: Any) -> Problem:
        """The same problem with some parameters changed (e.g. a mismatched plant)."""
        changed = type(self)(self.params.replace(**overrides))
        changed.name = self.name  # an imported problem is named by its import path
        return changed

    @property
    def spec(self) -> dict[str, Any]:
        """JSON-able identity: name and every parameter (for manifests and checkpoints)."""
        return {"name": self.name, "params": self.params.as_dict()}

    def rollout(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States ``x_0..x_N`` (numpy, batched): ``x0 (..., n_x)``, ``u (..., N, n_u)``."""
        xs = [np.asarray(x0, dtype=float)]
        for i in range(u.shape[-2]):
            xs.append(self.step(xs[-1], u[..., i, :], numpy_ops))
        return np.stack(xs, axis=-2)

    def stage_costs(self, x0: np.ndarray, u: np.ndarray, r: np.ndarray) -> np.ndarray:
        """``l(x_i, r_i, u_{i-1})`` for i = 1..N (numpy, batched), shape ``(..., N)``."""
        x = self.rollout(x0, u)
        return self.utility(x[..., 1:, :], np.asarray(r)[..., : u.shape[-2], :], u, numpy_ops)

    def cost(self, x0: np.ndarray, u: np.ndarray, r: np.ndarray) -> np.ndarray:
        """``V = sum_i l(x_i, r_i, u_{i-1}) + V_f(x_N, r_N)`` of a control sequence from ``x0``."""
        return self.trajectory_cost(self.rollout(x0, u), u, r)

    def trajectory_cost(self, x: np.ndarray, u: np.ndarray, r: np.ndarray) -> np.ndarray:
        """``V`` of states ``x (..., N+1, n_x)`` already rolled out from ``u (..., N, n_u)``."""
        n = u.shape[-2]
        r = np.asarray(r)
        total = self.utility(x[..., 1:, :], r[..., :n, :], u, numpy_ops).sum(axis=-1)
        if self.has_terminal_cost:
            total = total + self.terminal_cost(x[..., -1, :], r[..., n - 1, :], numpy_ops)
        return total

    def path_constraints(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``h(x_i, u_{i-1})`` (numpy, batched) for states ``x (..., N+1, n_x)`` reached by
        ``u (..., N, n_u)``, shape ``(..., N, n_h)``; ``(..., N, 0)`` without constraints."""
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        if not self.n_h:
            return np.zeros((*u.shape[:-1], 0))
        return np.asarray(self.constraints(x[..., 1:, :], u, numpy_ops), dtype=float)

    @cached_property
    def casadi_step(self) -> casadi.Function:
        """``f(x, u)`` as an SX CasADi Function (used by the NLPs and code generation)."""
        x = casadi.SX.sym("x", self.n_x)
        u = casadi.SX.sym("u", self.n_u)
        return casadi.Function("f", [x, u], [self.step(x, u, casadi_ops)], ["x", "u"], ["x_next"])

    @cached_property
    def casadi_utility(self) -> casadi.Function:
        """``l(x_next, r, u)`` as an SX CasADi Function."""
        x = casadi.SX.sym("x", self.n_x)
        r = casadi.SX.sym("r", self.n_r)
        u = casadi.SX.sym("u", self.n_u)
        return casadi.Function(
            "l", [x, r, u], [self.utility(x, r, u, casadi_ops)], ["x_next", "r", "u"], ["l"]
        )

    @cached_property
    def casadi_constraints(self) -> casadi.Function:
        """``h(x_next, u)`` as an SX CasADi Function, ``n_h`` outputs (0 rows without constraints)."""
        x = casadi.SX.sym("x", self.n_x)
        u = casadi.SX.sym("u", self.n_u)
        h = self.constraints(x, u, casadi_ops) if self.n_h else casadi.SX(0, 1)
        return casadi.Function("h", [x, u], [casadi.reshape(h, self.n_h, 1)], ["x_next", "u"], ["h"])

    @cached_property
    def casadi_terminal(self) -> casadi.Function:
        """``V_f(x_N, r_N)`` as an SX CasADi Function (0 without a terminal cost)."""
        x = casadi.SX.sym("x", self.n_x)
        r = casadi.SX.sym("r", self.n_r)
        v = self.terminal_cost(x, r, casadi_ops) if self.has_terminal_cost else casadi.SX(0)
        return casadi.Function("V_f", [x, r], [v], ["x_last", "r_last"], ["V_f"])

    def describe(self) -> dict[str, Any]:
        """What ``harness problems`` lists: sizes, bounds, constraints, defaults and source."""
        return {
            "name": self.name,
            "n_x": self.n_x,
            "n_u": self.n_u,
            "n_r": self.n_r,
            "states": [
                f"{n} [{u}]" if u else n
                for n, u in zip(self.state_names, self.state_units or ("",) * self.n_x, strict=True)
            ],
            "controls": list(self.control_names or (f"u{i}" for i in range(self.n_u))),
            "u_min": self.u_min.tolist(),
            "u_max": self.u_max.tolist(),
            "constraints": list(self.constraint_names),
            "terminal_cost": self.has_terminal_cost,
            "dt": self.dt,
            "model": self.model_kind,
            "N_max": self.N_max,
            "sampler": self.sampler_file,
            "reference": self.closed_loop_reference,
            "source": self.source,
        }

    @property
    def model_kind(self) -> str:
        """How ``step`` is made: ``discrete`` here, the integrator for continuous-time models."""
        return "discrete"

    def check_point(self, x0: Any, ref: Any, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Validate one ``(x0, r)`` for an N-step problem; return them as float arrays.

        ``x0`` has ``n_x`` finite numbers; ``ref`` has at least ``horizon`` finite
        references (``r_i`` is the reference for ``x_i``, i = 1..N) of ``n_r`` numbers each
        (leading axes of length 1, a batch of one, are allowed). ``horizon`` is an integer
        >= 0 (0: no reference is needed). Anything else (strings, booleans, None, ragged
        lists, an int too large for a float) raises :class:`ProblemError`, never another error.
        """

        def numbers(value: Any, what: str) -> np.ndarray:
            try:
                arr = np.asarray(value)
            except (TypeError, ValueError, OverflowError, RecursionError):
                raise ProblemError(f"{what} must be a list of numbers") from None
            # str, bool, None and objects (an int > 1e308) are refused; so are booleans that numpy
            # would silently turn into numbers when mixed with them ([true, 0.5])
            if arr.dtype.kind not in "iuf" or (
                not isinstance(value, np.ndarray)
                and any(isinstance(v, (bool, np.bool_)) for v in np.asarray(value, dtype=object).flat)
            ):
                raise ProblemError(f"{what} must be a list of numbers")
            return arr.astype(float)

        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)):
            raise ProblemError(f"horizon must be an integer, got {horizon!r}")
        if horizon < 0:
            raise ProblemError(f"horizon must be >= 0, got {horizon}")
        x0 = numbers(x0, "x0").reshape(-1)
        if x0.shape != (self.n_x,):
            raise ProblemError(f"x0 needs {self.n_x} values ({', '.join(self.state_names)}), got {x0.size}")
        if not np.all(np.isfinite(x0)):
            raise ProblemError(f"x0 must be finite, got {x0.tolist()}")
        ref = numbers(ref, "ref")
        if ref.size % self.n_r or (
            ref.ndim >= 2 and (ref.shape[-1] != self.n_r or any(d != 1 for d in ref.shape[:-2]))
        ):
            raise ProblemError(f"ref must be references of {self.n_r} value(s) each, got shape {ref.shape}")
        ref = ref.reshape(-1, self.n_r)
        if ref.shape[0] < horizon:
            raise ProblemError(f"horizon {horizon} needs {horizon} reference values, got {ref.shape[0]}")
        if not np.all(np.isfinite(ref)):
            raise ProblemError("reference values must be finite")
        return x0, ref


INTEGRATORS = ("euler", "rk4")


def integrate(derivative: Any, x: Any, u: Any, dt: float, method: str, substeps: int, ops: Ops) -> Any:
    """``x(t + dt)`` of ``dx/dt = derivative(x, u, ops)`` with ``u`` held: ``substeps`` steps of
    explicit Euler or classical RK4 (written with ``ops``: numpy, torch and CasADi alike)."""
    if method not in INTEGRATORS:
        raise ProblemError(f"unknown integrator {method!r}; known: {', '.join(INTEGRATORS)}")
    h = dt / substeps
    for _ in range(substeps):
        k1 = derivative(x, u, ops)
        if method == "euler":
            x = x + h * k1
            continue
        k2 = derivative(x + 0.5 * h * k1, u, ops)
        k3 = derivative(x + 0.5 * h * k2, u, ops)
        k4 = derivative(x + h * k3, u, ops)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


class ContinuousTimeProblem(Problem):
    """A problem given by ``dx/dt = derivative(x, u)``; ``step`` integrates one sampling period
    with :attr:`integrator` in :attr:`substeps` steps (zero-order hold on ``u``)."""

    integrator: str = "rk4"
    substeps: int = 1

    @abstractmethod
    def derivative(self, x: Any, u: Any, ops: Ops) -> Any:
        """Continuous-time ``dx/dt``."""

    def step(self, x: Any, u: Any, ops: Ops) -> Any:
        return integrate(self.derivative, x, u, self.dt, self.integrator, self.substeps, ops)

    @property
    def model_kind(self) -> str:
        return f"{self.integrator} x{self.substeps}"
