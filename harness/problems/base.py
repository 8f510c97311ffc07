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
import numbers
from abc import ABC, abstractmethod
from functools import cached_property
from typing import Any, ClassVar

import casadi
import numpy as np

from harness.errors import HarnessError
from harness.ops import Ops, casadi_ops, numpy_ops


class ProblemError(HarnessError):
    """A problem spec, parameter or input that cannot be used."""


def exact(value: float) -> str:
    """The shorter of ``:g`` and ``repr`` that is still the same number: ``1e+09``, ``1e-320``,
    ``3.0000001`` (never ``3``, as ``:g`` alone would write it)."""
    value = float(value)
    short = f"{value:g}"
    if not math.isfinite(value) or (float(short) == value and len(short) <= len(repr(value))):
        return short
    return repr(value)


@dataclasses.dataclass(frozen=True)
class Range:
    """Where a parameter is valid: between ``low`` and ``high``, each bound included or not; an
    integer if ``integer``. Non-finite values are never valid."""

    low: float = -math.inf
    high: float = math.inf
    low_included: bool = True
    high_included: bool = True
    integer: bool = False

    def contains(self, value: float) -> bool:
        above = value >= self.low if self.low_included else value > self.low
        below = value <= self.high if self.high_included else value < self.high
        return math.isfinite(value) and above and below and (not self.integer or float(value).is_integer())

    def __str__(self) -> str:
        """``"> 0"``, ``">= 1 and < 10"``, ``"an integer >= 3 and <= 40"``, ``"finite"``."""
        sides = []
        if self.low > -math.inf:
            sides.append(f"{'>=' if self.low_included else '>'} {exact(self.low)}")
        if self.high < math.inf:
            sides.append(f"{'<=' if self.high_included else '<'} {exact(self.high)}")
        text = " and ".join(sides)
        if self.integer:
            return f"an integer {text}".rstrip()
        return text or "finite"


def param(
    default: float,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    integer: bool = False,
) -> Any:
    """A :class:`Params` field with its valid range: ``dt: float = param(0.05, gt=0)``.

    ``gt``/``ge`` is the lower bound (excluded/included), ``lt``/``le`` the upper one; a size
    (``integer=True``) needs an upper bound, so that no spec can ask for unbounded memory.

    Every built-in problem gives each parameter a closed range with both ends where its model
    means something, so no spec solves nonsense to "optimal": a sampling period in [1e-4, 1] s
    (the CSTR's, in hours, from 0.36 s to 6 min); a speed that is divided by at least 1 m/s;
    masses, lengths, stiffnesses and bounds within about three decades either side of the
    default; weights from 0 (or a small positive floor where the problem must stay strictly
    convex) to 1e3 times the default; a friction coefficient at most 2. Defaults and every
    value the repository's specs use lie inside.
    """
    if (gt is not None and ge is not None) or (lt is not None and le is not None):
        raise TypeError("param: give at most one lower bound (gt or ge) and one upper bound (lt or le)")
    if integer and lt is None and le is None:
        raise TypeError("param: an integer size needs an upper bound (lt or le)")
    bounds = Range(
        low=-math.inf if gt is None and ge is None else float(gt if gt is not None else ge),
        high=math.inf if lt is None and le is None else float(lt if lt is not None else le),
        low_included=gt is None,
        high_included=lt is None,
        integer=integer,
    )
    return dataclasses.field(default=default, metadata={"range": bounds})


#: the range of a parameter declared without :func:`param`: any finite number
ANY_FINITE = Range()


@dataclasses.dataclass(frozen=True)
class Params:
    """Base for a problem's parameters; subclasses are frozen dataclasses of numbers.

    Each field declares its valid range with :func:`param`; :attr:`ordered` names pairs of
    fields that must satisfy ``low < high`` (bounds of a box). Every instance is validated when
    it is made, so a spec (command line, stored file or Python) can never build a problem with
    a parameter out of range, NaN or infinite.
    """

    #: ``(low, high)`` field pairs with ``low < high`` required
    ordered: ClassVar[tuple[tuple[str, str], ...]] = ()

    def __post_init__(self) -> None:
        ranges = self.ranges()
        for name, value in self.as_dict().items():
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
                raise ProblemError(f"parameter {name} must be a number, got {value!r}")
            if not ranges[name].contains(value):
                finite = "" if math.isfinite(value) or ranges[name] == ANY_FINITE else "finite and "
                raise ProblemError(f"parameter {name} must be {finite}{ranges[name]}, got {exact(value)}")
        for low, high in self.ordered:
            if not getattr(self, low) < getattr(self, high):
                raise ProblemError(
                    f"need {low} < {high}, got {low} = {exact(getattr(self, low))} and {high} = "
                    f"{exact(getattr(self, high))}"
                )

    @classmethod
    def ranges(cls) -> dict[str, Range]:
        """Every parameter's valid range (:data:`ANY_FINITE` where none is declared)."""
        return {f.name: f.metadata.get("range", ANY_FINITE) for f in dataclasses.fields(cls)}

    def replace(self, **overrides: Any) -> Params:
        """These parameters with some changed; values may be numbers or their text (a spec)."""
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
    #: True only when every N-step problem is convex, so a certified optimum is the optimum; a
    #: problem that does not say so gets the structured multistart of :mod:`harness.solvers.starts`
    convex: bool = False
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

    def terminal_set(self, x: Any, ops: Ops) -> Any:
        """``h_f(x) <= 0``: a set the :meth:`backup` controller keeps every constraint in and never
        leaves (control invariant), which a safety layer's guarantee rests on; None when a problem
        declares none (its safety layer then checks each candidate's horizon only)."""
        return None

    def backup(self, x: Any, ops: Ops) -> Any:
        """``kappa_f(x)``: the controller that keeps :meth:`terminal_set` invariant (within the
        control bounds); None with no terminal set."""
        return None

    @property
    def has_terminal_set(self) -> bool:
        return type(self).terminal_set is not Problem.terminal_set

    @property
    def n_h(self) -> int:
        return len(self.constraint_names)

    @property
    def constraint_scale(self) -> np.ndarray:
        """The size of what each ``h_j`` compares (``v_max`` in ``v - v_max <= 0``), shape ``(n_h,)``:
        the certificate judges ``h_j`` over ``max(1, |scale_j|)``. Ones (absolute) unless a problem
        says otherwise; a constraint written in units of its own range (the CSTR's) needs nothing."""
        return np.ones(self.n_h)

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
        """The same problem with some parameters changed (e.g. a mismatched plant); parameters out
        of range, or a class of one's own that raises on them, are a :class:`ProblemError`."""
        params = self.params.replace(**overrides)
        try:
            changed = type(self)(params)
        except ProblemError:
            raise
        except Exception as err:  # the problem author's constructor
            raise ProblemError(
                f"{self.name} cannot be built with {params.as_dict()}: "
                f"{type(err).__name__}: {first_line(err)}"
            ) from None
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
            "parameters": {
                name: {"value": value, "range": str(self.params.ranges()[name])}
                for name, value in self.params.as_dict().items()
            },
        }

    @property
    def model_kind(self) -> str:
        """How ``step`` is made: ``discrete`` here, the integrator for continuous-time models."""
        return "discrete"

    def validate(self) -> None:
        """Raise :class:`ProblemError` unless what the problem declares agrees with itself.

        Sizes are positive integers; names are strings, and names and units have one entry per
        state, control and reference; the x0 box, the control bounds, the reference range,
        ``constraint_scale`` and ``dt`` are numbers of the declared shapes (x0 box, ``dt``,
        reference range and constraint scale finite, no NaN bound, lower <= upper); and
        ``step``, ``utility``, ``constraints`` and ``terminal_cost`` give values of their declared
        shapes at one point (the middle of the x0 box, the control nearest 0).
        The problem loaders call this, so a class of one's own that is inconsistent is one
        error line, not a traceback deep inside a solver.
        """
        for size in ("n_x", "n_u", "n_r", "N_max"):
            value = getattr(self, size)
            if not _is_count(value, math.inf):
                raise ProblemError(f"{size} must be an integer >= 1, got {value!r}")
        for text in ("name", "closed_loop_reference", "source", "sampler_file"):
            value = getattr(self, text)
            if not isinstance(value, str) and not (text == "sampler_file" and value is None):
                raise ProblemError(f"{text} must be a string, got {value!r}")
        for names, size, optional in (
            ("state_names", "n_x", False),
            ("state_units", "n_x", True),
            ("control_names", "n_u", True),
            ("control_units", "n_u", True),
            ("reference_names", "n_r", True),
            ("constraint_names", None, True),
        ):
            value = getattr(self, names)
            if not isinstance(value, (tuple, list)) or not all(isinstance(v, str) for v in value):
                raise ProblemError(f"{names} must be a tuple of strings, got {value!r}")
            wanted = getattr(self, size) if size else len(value)
            if len(value) != wanted and not (optional and not value):
                raise ProblemError(f"{names} has {len(value)} entries, but {size} is {wanted}")
        low, high = self._vector("x0_low", self.n_x), self._vector("x0_high", self.n_x)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low <= high)):
            raise ProblemError(
                f"x0_low and x0_high must be finite with x0_low <= x0_high, got {low} and {high}"
            )
        u_max, u_min = self._vector("u_max", self.n_u), self._vector("u_min", self.n_u)
        if not np.all(u_min <= u_max):  # False for NaN too; an unbounded control (inf) is allowed
            raise ProblemError(f"u_min and u_max must satisfy u_min <= u_max, got {u_min} and {u_max}")
        r_low, r_high = self._vector("ref_low", None), self._vector("ref_high", None)
        if not (np.isfinite(r_low) and np.isfinite(r_high) and r_low <= r_high):
            raise ProblemError(
                f"ref_low and ref_high must be finite with ref_low <= ref_high, got {r_low} and {r_high}"
            )
        if not np.all(np.isfinite(self._vector("constraint_scale", self.n_h))):
            raise ProblemError(f"constraint_scale must be finite, got {self.constraint_scale}")
        dt = self._vector("dt", None)
        if not (np.isfinite(dt) and dt > 0):
            raise ProblemError(f"dt (the sampling period) must be a finite number > 0, got {dt}")
        mid = (low + high) / 2, np.clip(0.0, u_min, u_max), np.full(self.n_r, (r_low + r_high) / 2)
        self._check_functions(*mid)

    def _vector(self, attr: str, size: int | None) -> np.ndarray:
        """An attribute as floats of shape ``(size,)`` (``()`` for ``size=None``), or ProblemError."""
        try:
            value = np.asarray(getattr(self, attr), dtype=float)
        except Exception as err:  # a property of the user's raising anything, or not numbers
            raise ProblemError(f"{attr}: {type(err).__name__}: {first_line(err)}") from None
        shape = () if size is None else (size,)
        if value.shape != shape:
            raise ProblemError(f"{attr} must have shape {shape}, got {value.shape}")
        return value

    def _check_functions(self, x: np.ndarray, u: np.ndarray, r: np.ndarray) -> None:
        """The model's functions at ``(x, u, r)`` give the declared shapes (values are not judged)."""
        scalar = [(), (1,)]  # a cost written elementwise on a one-state problem is a 1-vector
        ops = numpy_ops
        calls = [
            ("step(x, u)", [(self.n_x,)], lambda: self.step(x, u, ops)),
            ("utility(x_next, r, u)", scalar, lambda: self.utility(self.step(x, u, ops), r, u, ops)),
        ]
        if self.n_h:
            calls.append(("constraints(x_next, u)", [(self.n_h,)], lambda: self.constraints(x, u, ops)))
        if self.has_terminal_cost:
            calls.append(("terminal_cost(x_last, r_last)", scalar, lambda: self.terminal_cost(x, r, ops)))
        for what, shapes, call in calls:
            try:
                with np.errstate(all="ignore"):
                    got = np.shape(call())
            except Exception as err:
                raise ProblemError(f"{what} raised {type(err).__name__}: {first_line(err)}") from None
            if got not in shapes:
                raise ProblemError(f"{what} must return shape {shapes[0]}, got {got}")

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

    def check_input(self, x0: Any, ref: Any, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`check_point` for a point a user gives (command line, points file), which must
        also be of a sane size: each ``|x0_j|`` at most :data:`INPUT_SCALE` times the larger of
        1 and the x0 box's bounds for that state, each reference value at most INPUT_SCALE times
        the larger of 1 and the reference range's bounds. A value far beyond (``--ref 1e308``)
        is an input error, not a solver that ends in NaN."""
        x0, ref = self.check_point(x0, ref, horizon)
        low, high = np.asarray(self.x0_low, dtype=float), np.asarray(self.x0_high, dtype=float)
        x_limit = INPUT_SCALE * np.maximum(1.0, np.maximum(np.abs(low), np.abs(high)))
        far = np.flatnonzero(np.abs(x0) > x_limit)
        if far.size:
            j = int(far[0])
            raise ProblemError(
                f"x0 value {exact(x0[j])} for {self.state_names[j]} is beyond the sane magnitude "
                f"{exact(x_limit[j])} ({exact(INPUT_SCALE)} x the x0 box)"
            )
        r_limit = INPUT_SCALE * max(1.0, abs(float(self.ref_low)), abs(float(self.ref_high)))
        beyond = ref[np.abs(ref) > r_limit]
        if beyond.size:
            raise ProblemError(
                f"reference value {exact(beyond[0])} is beyond the sane magnitude {exact(r_limit)} "
                f"({exact(INPUT_SCALE)} x the reference range)"
            )
        return x0, ref


#: how far beyond the x0 box and the reference range a user's point may go (:meth:`Problem.check_input`)
INPUT_SCALE = 1e3

INTEGRATORS = ("euler", "rk4")
#: the most integration steps per sampling period a model or plant may ask for (bounded memory:
#: CasADi builds every step into one expression graph)
MAX_SUBSTEPS = 1000


def _is_count(value: Any, most: float) -> bool:
    """``value`` is an integer (not a bool) in ``[1, most]``."""
    return not isinstance(value, bool) and isinstance(value, (int, np.integer)) and 1 <= value <= most


def first_line(err: BaseException) -> str:
    """An error's message up to its first line break (every harness error is one line)."""
    return str(err).partition("\n")[0]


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

    def validate(self) -> None:
        """:meth:`Problem.validate`, and a known integrator with 1..MAX_SUBSTEPS steps."""
        if self.integrator not in INTEGRATORS:
            raise ProblemError(f"unknown integrator {self.integrator!r}; known: {', '.join(INTEGRATORS)}")
        if not _is_count(self.substeps, MAX_SUBSTEPS):
            raise ProblemError(
                f"substeps must be an integer >= 1 and <= {MAX_SUBSTEPS}, got {self.substeps!r}"
            )
        super().validate()
