"""Loaders behind the built-in policy kinds: ``(arg, problem) -> Policy``.

Each imports its backend only when used, so a missing optional dependency
shows up as a clear :class:`PolicyError`, not as an import crash at start-up.
"""

from __future__ import annotations

from harness.problems import Problem, parse_overrides
from policies.base import Policy, PolicyError


def _need_problem(kind: str, problem: Problem | None) -> Problem:
    if problem is None:
        raise PolicyError(f"policy kind {kind!r} needs a problem (--problem, or the dataset's)")
    return problem


def solver(arg: str, problem: Problem | None) -> Policy:
    """``solver:NAME`` or ``solver:NAME,key=value,...`` (solver options)."""
    from policies.exact import SolverPolicy

    name, _, opts = arg.partition(",")
    return SolverPolicy(_need_problem("solver", problem), name or "ipopt", parse_overrides(opts))


def closed_form(arg: str, problem: Problem | None) -> Policy:
    from policies.exact import ClosedFormPolicy

    return ClosedFormPolicy(_need_problem("closed-form", problem))


def zero(arg: str, problem: Problem | None) -> Policy:
    from policies.exact import ZeroPolicy

    return ZeroPolicy(_need_problem("zero", problem))


def _not_yet(kind: str) -> PolicyError:
    return PolicyError(f"policy kind {kind!r} is not available in this build")


def rmpc(arg: str, problem: Problem | None) -> Policy:
    raise _not_yet("rmpc")


def mlp(arg: str, problem: Problem | None) -> Policy:
    raise _not_yet("mlp")


def onnx(arg: str, problem: Problem | None) -> Policy:
    raise _not_yet("onnx")


def casadi(arg: str, problem: Problem | None) -> Policy:
    raise _not_yet("casadi")
