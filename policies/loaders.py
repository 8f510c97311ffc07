"""Loaders behind the built-in policy kinds: ``(arg, problem) -> Policy``.

Each imports its backend only when used, so start-up needs none of them. The
``onnx`` and ``casadi`` kinds first import their runtime (onnxruntime, casadi); if
that fails they raise a :class:`PolicyError` naming the package.
"""

from __future__ import annotations

import importlib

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


def rmpc(arg: str, problem: Problem | None) -> Policy:
    """``rmpc:PATH``: a checkpoint from ``harness train`` (torch)."""
    from policies.rmpc import load_rmpc

    return load_rmpc(_need_path("rmpc", arg), problem)


def mlp(arg: str, problem: Problem | None) -> Policy:
    """``mlp:PATH``: the fixed-horizon baseline from ``harness train --policy mlp``."""
    from policies.mlp import load_mlp

    return load_mlp(_need_path("mlp", arg), problem)


def onnx(arg: str, problem: Problem | None) -> Policy:
    """``onnx:PATH``: a model from ``harness export --format onnx`` (ONNX Runtime)."""
    _require("onnx", "onnxruntime")
    from policies.onnx_backend import load_onnx

    return load_onnx(_need_path("onnx", arg), problem)


def casadi(arg: str, problem: Problem | None) -> Policy:
    """``casadi:PATH``: a serialized CasADi Function from ``harness export --format casadi``."""
    _require("casadi", "casadi")
    from policies.casadi_backend import load_casadi

    return load_casadi(_need_path("casadi", arg), problem)


def _need_path(kind: str, arg: str) -> str:
    if not arg:
        raise PolicyError(f"policy kind {kind!r} needs a file: {kind}:PATH")
    return arg


def _require(kind: str, package: str) -> None:
    """Import ``package`` or raise a :class:`PolicyError` that names it."""
    try:
        importlib.import_module(package)
    except ImportError as err:
        reason = str(err).partition("\n")[0]
        raise PolicyError(
            f"policy kind {kind!r} needs the {package} package, which cannot be imported ({reason})"
        ) from None
