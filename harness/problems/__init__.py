"""Problem registry: ``get_problem("vehicle")`` or ``get_problem("vehicle:mass=1650,mu=0.8")``.

Third-party packages add problems through the ``harness.problems`` entry point
group (``name = "package.module:ProblemClass"``); the class is called with no
arguments and must implement :class:`~harness.problems.base.Problem`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib.metadata import entry_points

from harness.problems.base import Params, Problem, ProblemError
from harness.problems.lq import LinearVehicle
from harness.problems.vehicle import Vehicle, VehicleParams

BUILTIN: dict[str, Callable[[], Problem]] = {"vehicle": Vehicle, "lq": LinearVehicle}


def available_problems() -> dict[str, Callable[[], Problem]]:
    found = dict(BUILTIN)
    for ep in entry_points(group="harness.problems"):
        found.setdefault(ep.name, lambda ep=ep: ep.load()())
    return found


def parse_overrides(text: str) -> dict[str, str]:
    """``"mass=1650,mu=0.8"`` -> ``{"mass": "1650", "mu": "0.8"}``."""
    out: dict[str, str] = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ProblemError(f"expected key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _split_spec(spec: str) -> tuple[str, str]:
    """``"vehicle:mass=1"`` -> ``("vehicle", "mass=1")``; an import path keeps its own colon:
    ``"mypkg.mod:Cls:mass=1"`` -> ``("mypkg.mod:Cls", "mass=1")``."""
    head, _, rest = spec.partition(":")
    if "." in head and rest:
        attr, _, rest = rest.partition(":")
        return f"{head}:{attr}", rest
    return head, rest


def _import_problem(path: str) -> Problem:
    module, _, attr = path.partition(":")
    try:
        problem = getattr(importlib.import_module(module), attr)()
    except (ImportError, AttributeError) as err:
        raise ProblemError(f"cannot import problem {path!r}: {err}") from None
    if not isinstance(problem, Problem):
        raise ProblemError(f"{path!r} did not give a harness Problem")
    problem.name = path  # so manifests and checkpoints find it again
    return problem


def get_problem(spec: str | dict | Problem) -> Problem:
    """A problem from a spec string or a stored ``Problem.spec``.

    Spec strings: ``name[:key=value,...]`` for registered problems, or
    ``package.module:Class[:key=value,...]`` for a problem class of your own.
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
        problem = factories[name]()
    elif ":" in name:
        problem = _import_problem(name)
    else:
        raise ProblemError(
            f"unknown problem {name!r}; available: {', '.join(sorted(factories))}, or package.module:Class"
        )
    return problem.with_params(**overrides) if overrides else problem


__all__ = [
    "LinearVehicle",
    "Params",
    "Problem",
    "ProblemError",
    "Vehicle",
    "VehicleParams",
    "available_problems",
    "get_problem",
]
