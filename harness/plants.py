"""Plants for closed-loop runs: the system the controller acts on, which may differ from its model.

The paper's HIL plant differs from the training model; these specs reproduce that gap while the
model (and exact MPC) stays nominal. Spec syntax:

``model``
    the nominal model itself (``problem.step``).
``NAME:key=value,...``
    the same model with other parameters, e.g. ``vehicle:mass=1650,mu=0.8``; ``NAME`` must be the
    model's problem name (an import path ``pkg.mod:Class`` for a problem of your own).
``rk4[:substeps=K][,key=value,...]``
    a finer integration of the continuous-time model ``problem.derivative(x, u, ops)``: ``K``
    classical Runge-Kutta steps (default 10, at most 1000) per sampling period with a zero-order
    hold on ``u``; extra ``key=value`` pairs change parameters too (``rk4:substeps=20,mu=0.8``).

Costs are always evaluated with the model's utility (the plant only moves the state).

Without ``--plant`` the plant check uses :func:`default_plants`: the parameter perturbation a
problem declares in its optional class attribute ``plant_perturbation`` (``{"mass": 1650, "mu":
0.8}`` becomes ``NAME:mass=1650,mu=0.8``) and, for a continuous-time model, RK4 ten times finer
than the model's own integration. A problem with neither gets no default plant, and the plant
check is skipped with that reason in the report.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi
import numpy as np

from harness.errors import HarnessError
from harness.ops import casadi_ops, numpy_ops
from harness.problems import Problem, ProblemError, parse_overrides
from harness.problems.base import MAX_SUBSTEPS, integrate


class PlantError(HarnessError):
    """A plant spec that cannot be used with the model (the CLI exits 2)."""


@dataclass(frozen=True)
class Plant:
    """``step(x, u)`` of the simulated system (numpy, batched on the leading axes)."""

    spec: str
    dynamics: Problem  # the model with the plant's parameters
    substeps: int = 0  # 0: the model's own discrete step; K > 0: K RK4 steps of ``derivative``

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        if not self.substeps:
            return self.dynamics.step(x, u, numpy_ops)
        x = np.asarray(x, dtype=float)
        flat_x = x.reshape(-1, self.dynamics.n_x)
        flat_u = np.broadcast_to(u, (*x.shape[:-1], self.dynamics.n_u)).reshape(-1, self.dynamics.n_u)
        out = self._rk4.map(flat_x.shape[0])(flat_x.T, flat_u.T)
        return np.asarray(out).T.reshape(x.shape)

    @cached_property
    def _rk4(self) -> casadi.Function:
        """One sampling period of classical RK4 as CasADi SX (numpy would cost ~40 Python calls a step)."""
        pb = self.dynamics
        x0, u = casadi.SX.sym("x", pb.n_x), casadi.SX.sym("u", pb.n_u)
        x = integrate(pb.derivative, x0, u, pb.dt, "rk4", self.substeps, casadi_ops)
        return casadi.Function("rk4", [x0, u], [x])


def _with_params(model: Problem, overrides: dict[str, str], spec: str) -> Problem:
    try:
        return model.with_params(**overrides) if overrides else model
    except ProblemError as err:
        raise PlantError(f"plant {spec!r}: {err}") from None


def parse_plant(spec: str, model: Problem) -> Plant:
    """The plant a spec names for ``model`` (see the module docstring), or :class:`PlantError`."""
    spec = spec.strip()
    if spec == model.name or spec.startswith(f"{model.name}:"):  # a problem's name may hold a colon
        name, rest = model.name, spec[len(model.name) + 1 :]
    else:
        name, _, rest = spec.partition(":")
    try:
        overrides = parse_overrides(rest)
    except ProblemError as err:
        raise PlantError(f"plant {spec!r}: {err}") from None
    if name == "model" and not overrides:
        return Plant(spec, model)
    if name == "rk4":
        if not hasattr(model, "derivative"):
            raise PlantError(f"plant {spec!r}: problem {model.name!r} has no continuous-time model")
        try:
            substeps = int(overrides.pop("substeps", "10"))
        except ValueError:
            raise PlantError(f"plant {spec!r}: substeps must be an integer") from None
        if not 1 <= substeps <= MAX_SUBSTEPS:  # CasADi builds every step into one graph: bounded
            raise PlantError(f"plant {spec!r}: substeps must be >= 1 and <= {MAX_SUBSTEPS}, got {substeps}")
        return Plant(spec, _with_params(model, overrides, spec), substeps)
    if name == model.name:
        return Plant(spec, _with_params(model, overrides, spec))
    raise PlantError(
        f"unknown plant {spec!r} for problem {model.name!r}; use model, "
        f"{model.name}:key=value,... or rk4:substeps=K"
    )


def declared_perturbation(model: Problem) -> dict[str, float]:
    """The parameter changes of the problem's default mismatched plant (empty: it declares none)."""
    declared = getattr(model, "plant_perturbation", None)
    if declared is None:
        return {}
    if not isinstance(declared, dict) or not all(
        isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool)
        for k, v in declared.items()
    ):
        raise PlantError(
            f"problem {model.name!r}: plant_perturbation must map parameter names to numbers, "
            f"got {declared!r}"
        )
    return {k: float(v) for k, v in declared.items()}


def finer_substeps(model: Problem) -> int:
    """RK4 steps per period of the default integration plant: ten times the model's own RK4 steps
    (10 for an Euler model), so the plant is always finer than the model."""
    own = getattr(model, "substeps", 1) if getattr(model, "integrator", None) == "rk4" else 1
    return 10 * int(own)


def default_plants(model: Problem) -> list[str]:
    """The mismatched plants ``--checks plant`` uses without ``--plant``: the declared parameter
    perturbation, and a finer integration of a continuous-time model; empty when neither exists."""
    specs = []
    perturbation = declared_perturbation(model)
    if perturbation:
        values = ",".join(f"{k}={np.format_float_positional(v, trim='-')}" for k, v in perturbation.items())
        specs.append(f"{model.name}:{values}")
    if hasattr(model, "derivative"):
        specs.append(f"rk4:substeps={finer_substeps(model)}")
    return specs


def no_default_plant_reason(model: Problem) -> str:
    """Why :func:`default_plants` is empty for ``model``, in one line for the report."""
    return (
        f"no default mismatched plant for {model.name!r}: it has no continuous-time model (derivative) "
        "and declares no plant_perturbation; give --plant SPEC to run this check"
    )
