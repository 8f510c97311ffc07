"""The optimal control problem contract shared by solvers, training and checks.

A problem is a discrete-time system ``x_{i+1} = step(x_i, u_i)`` with a stage
cost ``utility(x_i, r_i, u_{i-1})`` (the paper's ``l``), both written once
against an :class:`~harness.ops.Ops` namespace. Everything else here (rollouts,
costs, the CasADi functions) is derived from those two methods.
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
    """A finite-horizon tracking problem ``min sum_i l(x_i, r_i, u_{i-1})``."""

    name: str
    n_x: int
    n_u: int
    n_r: int = 1
    state_names: tuple[str, ...]
    #: Box the default sampler draws ``x0`` from; also used to normalise inputs.
    x0_low: np.ndarray
    x0_high: np.ndarray
    #: Range references are expected to span (input normalisation).
    ref_low: float = -2.0
    ref_high: float = 2.0

    def __init__(self, params: Params) -> None:
        self.params = params

    # -- the single source of truth -------------------------------------------------
    @abstractmethod
    def step(self, x: Any, u: Any, ops: Ops) -> Any:
        """Next state ``x_{i+1} = f(x_i, u_i)``."""

    @abstractmethod
    def utility(self, x_next: Any, r: Any, u: Any, ops: Ops) -> Any:
        """Stage cost ``l(x_i, r_i, u_{i-1})`` of reaching ``x_next`` with control ``u``."""

    @property
    @abstractmethod
    def dt(self) -> float:
        """Sampling period in seconds."""

    @property
    @abstractmethod
    def u_max(self) -> np.ndarray:
        """Upper control bound, shape ``(n_u,)``; the lower bound is ``-u_max``."""

    @property
    def u_min(self) -> np.ndarray:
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
        """``V = sum_i l(x_i, r_i, u_{i-1})`` of a control sequence from ``x0``."""
        return self.stage_costs(x0, u, r).sum(axis=-1)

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
