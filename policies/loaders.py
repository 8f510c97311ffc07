"""Loaders behind the built-in policy kinds: ``(arg, problem) -> Policy``.

Each imports its backend only when used, so start-up needs none of them. The
``onnx`` and ``casadi`` kinds first import their runtime (onnxruntime, casadi); if
that fails they raise a :class:`PolicyError` naming the package.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from harness.policies.base import Policy, PolicyError

from harness.problems import Problem, parse_overrides


def _need_problem(kind: str, problem: Problem | None) -> Problem:
    if problem is None:
        raise PolicyError(f"policy kind {kind!r} needs a problem (--problem, or the dataset's)")
    return problem


def solver(arg: str, problem: Problem | None) -> Policy:
    """``solver:NAME`` or ``solver:NAME,key=value,...`` (solver options)."""
    from harness.policies.exact import SolverPolicy

    name, _, opts = arg.partition(",")
    return SolverPolicy(_need_problem("solver", problem), name or "ipopt", parse_overrides(opts))


def closed_form(arg: str, problem: Problem | None) -> Policy:
    from harness.policies.exact import ClosedFormPolicy

    return ClosedFormPolicy(_need_problem("closed-form", problem))


def zero(arg: str, problem: Problem | None) -> Policy:
    from harness.policies.exact import ZeroPolicy

    return ZeroPolicy(_need_problem("zero", problem))


def rmpc(arg: str, problem: Problem | None) -> Policy:
    """``rmpc:PATH`` (a checkpoint from ``harness train``, torch) or ``rmpc:pretrained/NAME``."""
    from harness.policies.rmpc import load_rmpc

    return load_rmpc(_need_path("rmpc", arg), problem)


def mlp(arg: str, problem: Problem | None) -> Policy:
    """``mlp:PATH``: the fixed-horizon baseline from ``harness train --policy mlp``."""
    from harness.policies.mlp import load_mlp

    return load_mlp(_need_path("mlp", arg), problem)


def stepmlp(arg: str, problem: Problem | None) -> Policy:
    """``stepmlp:PATH``: the step-indexed MLP baseline from ``harness train --policy stepmlp``."""
    from harness.policies.stepmlp import load_stepmlp

    return load_stepmlp(_need_path("stepmlp", arg), problem)


def onnx(arg: str, problem: Problem | None) -> Policy:
    """``onnx:PATH``: a model from ``harness export --format onnx`` (ONNX Runtime)."""
    _require("onnx", "onnxruntime")
    from harness.policies.onnx_backend import load_onnx

    return load_onnx(_need_path("onnx", arg), problem)


def casadi(arg: str, problem: Problem | None) -> Policy:
    """``casadi:PATH``: a serialized CasADi Function from ``harness export --format casadi``."""
    _require("casadi", "casadi")
    from harness.policies.casadi_backend import load_casadi

    return load_casadi(_need_path("casadi", arg), problem)


#: policies shipped with the package, addressable as ``KIND:pretrained/NAME``
PRETRAINED = Path(__file__).resolve().parent / "pretrained"
#: the file a ``KIND:pretrained/NAME`` spec names: ``NAME-KIND.EXT``
_SUFFIX = {"rmpc": ".pt", "mlp": ".pt", "stepmlp": ".pt", "onnx": ".onnx", "casadi": ".casadi"}


def behind_layer(prefix: str, arg: str, problem: Problem | None) -> Policy:
    """``PREFIX:SPEC``: the policy ``SPEC`` behind the safety layer ``PREFIX`` names
    (:data:`~harness.policies.safety.LAYERS`)."""
    from harness.policies import load_policy
    from harness.policies.safety import LAYERS, safety_layer

    if not arg:
        example = f"{prefix}:rmpc:pretrained/double_integrator"
        raise PolicyError(f"{prefix}:SPEC needs a policy to protect, e.g. {example}")
    return safety_layer(load_policy(arg, problem), project=LAYERS[prefix])


def safe(arg: str, problem: Problem | None) -> Policy:
    """``safe:SPEC``: the policy behind the safety layer (:mod:`harness.policies.safety`)."""
    return behind_layer("safe", arg, problem)


def filter_(arg: str, problem: Problem | None) -> Policy:
    """``filter:SPEC``: the safety layer with the filter's projection of each candidate control."""
    return behind_layer("filter", arg, problem)


def shipped(kind: str) -> list[str]:
    """The ``pretrained/NAME`` specs of ``kind`` the package ships."""
    tail = f"-{kind}{_SUFFIX.get(kind, '')}"
    return sorted(f"pretrained/{p.name[: -len(tail)]}" for p in PRETRAINED.glob(f"*{tail}"))


def _need_path(kind: str, arg: str) -> str:
    """A file path, or ``pretrained/NAME`` for a shipped policy (a file of that path, if there is
    one, wins: a user's own ``pretrained/`` folder is not shadowed)."""
    if not arg:
        raise PolicyError(f"policy kind {kind!r} needs a file: {kind}:PATH or {kind}:pretrained/NAME")
    if Path(arg).exists() or not arg.startswith("pretrained/"):
        return arg
    name = arg.removeprefix("pretrained/")
    for candidate in (PRETRAINED / f"{name}-{kind}{_SUFFIX.get(kind, '')}", PRETRAINED / name):
        if candidate.is_file() and candidate.parent == PRETRAINED:
            return str(candidate)
    known = ", ".join(shipped(kind)) or "none"
    raise PolicyError(f"no shipped {kind} policy {arg!r} (shipped: {known}) and no such file")


def _require(kind: str, package: str) -> None:
    """Import ``package`` or raise a :class:`PolicyError` that names it."""
    try:
        importlib.import_module(package)
    except ImportError as err:
        reason = str(err).partition("\n")[0]
        raise PolicyError(
            f"policy kind {kind!r} needs the {package} package, which cannot be imported ({reason})"
        ) from None
