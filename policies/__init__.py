"""Policy backends by spec string, the same in the CLI and in Python.

``load_policy("rmpc:checkpoints/vehicle.pt")``, ``load_policy("solver:ipopt", problem)``,
``load_policy("zero", problem)``, ``load_policy("mypackage.module:factory")``.

A spec is ``KIND[:ARG]``. Built-in kinds are listed in :data:`BUILTIN`; third-party
packages add kinds through the ``harness.policies`` entry point group, whose objects are
loaders ``(arg: str, problem: Problem | None) -> Policy``. Anything else of the form
``package.module:attr`` is imported and ``attr()`` (or ``attr(problem)`` when a problem
is given and it accepts one) must return a :class:`~harness.policies.base.Policy`.
"""

from __future__ import annotations

# the deprecated name 'policies', found in a source checkout: the same modules as harness.policies
if __name__ != "harness.policies":
    from harness.deprecated import alias

    alias(__name__, "harness.policies")

import importlib
import inspect
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from harness.policies.base import Policy, PolicyError

from harness.problems import Problem, get_problem

#: kind -> "module:loader"; loaders take (arg, problem) and are imported on first use
BUILTIN: dict[str, str] = {
    "solver": "harness.policies.loaders:solver",
    "closed-form": "harness.policies.loaders:closed_form",
    "zero": "harness.policies.loaders:zero",
    "rmpc": "harness.policies.loaders:rmpc",
    "mlp": "harness.policies.loaders:mlp",
    "stepmlp": "harness.policies.loaders:stepmlp",
    "onnx": "harness.policies.loaders:onnx",
    "casadi": "harness.policies.loaders:casadi",
    "safe": "harness.policies.loaders:safe",
    "filter": "harness.policies.loaders:filter_",
}


def _import(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def available_policies() -> dict[str, Callable[[str, Problem | None], Policy]]:
    found: dict[str, Callable] = {
        kind: (lambda arg, pb, t=t: _import(t)(arg, pb)) for kind, t in BUILTIN.items()
    }
    for ep in entry_points(group="harness.policies"):
        found.setdefault(ep.name, lambda arg, pb, ep=ep: ep.load()(arg, pb))
    return found


def load_policy(spec: str, problem: Problem | str | None = None) -> Policy:
    """A policy from its spec; ``problem`` is needed by kinds that do not store one."""
    pb = get_problem(problem) if problem is not None else None
    kind, _, arg = spec.partition(":")
    kinds = available_policies()
    if kind in kinds:
        policy = kinds[kind](arg, pb)
    elif "." in kind and arg:
        policy = _user_factory(spec, pb)
    else:
        raise PolicyError(
            f"unknown policy {spec!r}; available kinds: {', '.join(sorted(kinds))}, or package.module:factory"
        )
    if not isinstance(policy, Policy):
        raise PolicyError(f"{spec!r} did not give a Policy (needs name, problem, max_cycles, controls)")
    return policy


def _user_factory(spec: str, problem: Problem | None) -> Policy:
    try:
        factory = _import(spec)
    except (ImportError, AttributeError) as err:
        raise PolicyError(f"cannot import policy factory {spec!r}: {err}") from None
    takes_problem = problem is not None and len(inspect.signature(factory).parameters) > 0
    return factory(problem) if takes_problem else factory()


__all__ = ["Policy", "PolicyError", "available_policies", "load_policy"]
