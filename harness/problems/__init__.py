"""Problem registry: ``get_problem("vehicle")`` or ``get_problem("vehicle:mass=1650,mu=0.8")``.

Third-party packages add problems through the ``harness.problems`` entry point
group (``name = "package.module:ProblemClass"``); the class is called with no
arguments and must implement :class:`~harness.problems.base.Problem`.

Two doors, by who chose the problem:

* :func:`get_problem` takes a spec *the user* wrote (command line, Python): an import path
  ``package.module:Class`` is imported, because the user named that code.
* :func:`problem_from_stored` takes a spec *read from a file* (dataset manifest, checkpoint,
  export sidecar, training settings): a data file must never choose code to run, so only
  registered problems load from it; a problem known only by import path loads only when the
  user also names that same problem (``given``), and then the stored spec must be its spec.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable, Iterable
from importlib.metadata import entry_points
from typing import Any

from harness.problems.base import ContinuousTimeProblem, Params, Problem, ProblemError, first_line, param
from harness.problems.cartpole import CartPole
from harness.problems.chain import Chain, ChainParams
from harness.problems.cstr import CSTR
from harness.problems.double_integrator import DoubleIntegrator
from harness.problems.lq import LinearVehicle
from harness.problems.quadrotor import Quadrotor, QuadrotorParams
from harness.problems.vehicle import Vehicle, VehicleParams

BUILTIN: dict[str, Callable[[], Problem]] = {
    "vehicle": Vehicle,
    "lq": LinearVehicle,
    "double_integrator": DoubleIntegrator,
    "cartpole": CartPole,
    "cstr": CSTR,
    "chain": Chain,
    "quadrotor": Quadrotor,
}


def available_problems() -> dict[str, Callable[[], Problem]]:
    found = dict(BUILTIN)
    for ep in entry_points(group="harness.problems"):
        found.setdefault(ep.name, lambda ep=ep: ep.load()())
    return found


def parse_pairs(items: Iterable[str]) -> dict[str, str]:
    """``["mass=1650", "mu=0.8"]`` -> ``{"mass": "1650", "mu": "0.8"}``: the one key=value reader
    of every spec and repeated option (problems, plants, references, budget profiles, solver
    options, thresholds). A key given twice is an error, never a silent override."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ProblemError(f"expected key=value, got {item!r}")
        if key in out:
            raise ProblemError(
                f"{key} given twice ({key}={out[key]} and {key}={value.strip()}); give it once"
            )
        out[key] = value.strip()
    return out


def parse_overrides(text: str) -> dict[str, str]:
    """``"mass=1650,mu=0.8"`` -> ``{"mass": "1650", "mu": "0.8"}`` (see :func:`parse_pairs`)."""
    return parse_pairs(filter(None, (s.strip() for s in text.split(","))))


def _split_spec(spec: str) -> tuple[str, str]:
    """``"vehicle:mass=1"`` -> ``("vehicle", "mass=1")``; an import path keeps its own colon:
    ``"mypkg.mod:Cls:mass=1"`` -> ``("mypkg.mod:Cls", "mass=1")``."""
    head, _, rest = spec.partition(":")
    if "." in head and rest:
        attr, _, rest = rest.partition(":")
        return f"{head}:{attr}", rest
    return head, rest


def _import_factory(path: str) -> Callable[[], Problem]:
    """The class (or factory) at ``module:attr`` as a factory of the problem it names."""
    module, _, attr = path.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except Exception as err:  # the user's module may raise anything on import (SyntaxError too)
        raise ProblemError(
            f"cannot import problem {path!r}: {type(err).__name__}: {first_line(err)}"
        ) from None

    def make() -> Problem:
        problem = factory()
        if not isinstance(problem, Problem):
            raise ProblemError(f"{path!r} did not give a harness Problem")
        problem.name = path  # so manifests and checkpoints find it again
        return problem

    return make


def _build(name: str, make: Callable[[], Problem], overrides: dict[str, Any]) -> Problem:
    """``make()`` with ``overrides``, checked by :meth:`Problem.validate`: a class that raises or
    declares inconsistent names or shapes is one :class:`ProblemError` naming the problem."""
    try:
        problem = make()
        if overrides:
            problem = problem.with_params(**overrides)
        problem.validate()
    except ProblemError as err:
        raise ProblemError(f"problem {name!r}: {err}") from None
    except Exception as err:  # construction is the problem author's code: any error is theirs
        raise ProblemError(
            f"problem {name!r} cannot be built: {type(err).__name__}: {first_line(err)}"
        ) from None
    return problem


def get_problem(spec: str | dict | Problem) -> Problem:
    """A problem from a spec the caller vouches for: a string the user typed, a ``Problem.spec``
    dict the program built itself (a worker's task), or a Problem.

    Spec strings: ``name[:key=value,...]`` for registered problems, or
    ``package.module:Class[:key=value,...]`` for a problem class of your own (imported).
    Never pass a spec read from a file here: use :func:`problem_from_stored`. Every parameter
    must be within its declared range and the problem must pass :meth:`Problem.validate`;
    anything else is a one-line :class:`ProblemError`.
    """
    if isinstance(spec, Problem):
        return spec
    if isinstance(spec, dict):
        name, overrides = spec["name"], dict(spec.get("params", {}))
    else:
        name, rest = _split_spec(spec)
        overrides = parse_overrides(rest)
    factories = available_problems()
    if name in factories:
        return _build(name, factories[name], overrides)
    if ":" in name:
        return _build(name, _import_factory(name), overrides)
    raise ProblemError(
        f"unknown problem {name!r}; available: {', '.join(sorted(factories))}, or package.module:Class"
    )


def parse_stored_spec(spec: Any, source: str = "stored problem spec") -> tuple[str, dict[str, float]]:
    """``(name, params)`` of a stored spec after checking its shape (it came from a file); nothing
    is loaded. Raises :class:`ProblemError` prefixed by ``source``."""
    shape = 'a problem spec {"name": str, "params": {str: number}}'
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str) or not spec["name"]:
        raise ProblemError(f"{source}: expected {shape}, got {_short(spec)}")
    params = spec.get("params", {})
    numbers = isinstance(params, dict) and all(
        isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool)
        for k, v in params.items()
    )
    if not numbers:
        raise ProblemError(f"{source}: expected {shape}, got params {_short(params)}")
    unknown = sorted(set(spec) - {"name", "params"})
    if unknown:
        raise ProblemError(f"{source}: unexpected key(s) {', '.join(unknown)} in {shape}")
    return spec["name"], dict(params)


def _short(value: Any, limit: int = 80) -> str:
    text = json.dumps(value, default=repr)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def is_registered(name: str) -> bool:
    """Whether ``name`` is a built-in or an installed ``harness.problems`` entry point."""
    return name in available_problems()


def problem_from_stored(
    spec: Any, given: str | Problem | None = None, *, source: str = "stored problem spec"
) -> Problem:
    """The problem a file names (manifest, checkpoint, sidecar), without letting the file choose code.

    A registered problem (built-ins, ``harness.problems`` entry points) is built from the
    stored name and parameters; ``given`` is not consulted (callers that need the same problem
    compare specs themselves). Any other name (``package.module:Class``, or the name of a
    Problem class built in Python) loads only from ``given``, the problem the user named (a spec
    string as for :func:`get_problem`, or a Problem object), and only when the stored spec is
    ``given``'s spec. Raises :class:`ProblemError` (prefixed by ``source``) otherwise, saying
    how to name the problem.
    """
    name, params = parse_stored_spec(spec, source)
    factories = available_problems()
    if name in factories:
        try:
            return _build(name, factories[name], params)
        except ProblemError as err:
            raise ProblemError(f"{source}: {err}") from None
    named = None if given is None else get_problem(given)
    if named is not None and named.name == name:
        if not _same_params(named, params):
            stored = {"name": name, "params": params}
            raise ProblemError(
                f"{source} is for problem {json.dumps(stored)}, but the problem named is "
                f"{json.dumps(named.spec)}"
            )
        return named
    other = "" if named is None else f" (the problem named, {named.name!r}, is another one)"
    if ":" in name:
        raise ProblemError(
            f"{source}: problem {name!r} is loaded by import path, and a data file may not choose "
            f"code to run; name the problem yourself to use it (--problem {name} on the command "
            f"line, problem={name!r} or a Problem object in Python){other}"
        )
    raise ProblemError(
        f"{source}: unknown problem {name!r} (not registered here; available: "
        f"{', '.join(sorted(factories))}); pass the Problem object (problem=...) or install the "
        f"package that registers it{other}"
    )


def _same_params(problem: Problem, params: dict[str, float]) -> bool:
    """Every stored parameter has ``problem``'s value (a stored spec may omit the defaults)."""
    try:
        return not params or problem.with_params(**params).spec == problem.spec
    except ProblemError:
        return False


__all__ = [
    "CSTR",
    "CartPole",
    "Chain",
    "ChainParams",
    "ContinuousTimeProblem",
    "DoubleIntegrator",
    "LinearVehicle",
    "Params",
    "Problem",
    "ProblemError",
    "Quadrotor",
    "QuadrotorParams",
    "Vehicle",
    "VehicleParams",
    "available_problems",
    "get_problem",
    "is_registered",
    "param",
    "parse_overrides",
    "parse_pairs",
    "parse_stored_spec",
    "problem_from_stored",
]
