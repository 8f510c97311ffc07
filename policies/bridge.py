"""The problem's CasADi step as a torch operation: training's dynamics at CasADi's speed.

Training rolls the problem's dynamics forward through torch so the loss can be differentiated.
For a problem integrated with RK4 substeps (the CSTR: 4 substeps x 4 stages of a 30-op
right-hand side per step) that is thousands of tiny torch ops per iteration, and their
per-op overhead, forward and backward, was most of an iteration. The same step already exists
as a CasADi Function (:attr:`~harness.problems.Problem.casadi_step`, built from the one
definition the solvers use), so :class:`CasadiStep` evaluates it, and its reverse-mode
derivative for the backward pass, as two compiled calls over the whole batch (CasADi's
``map``), in float64, JIT-compiled once per process (a few seconds). The rows a balanced
rollout has not started are left out as in torch; smaller batches are padded to the mapped size.

Tests check it against the torch path (states and gradients) and against finite differences.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from functools import cache
from typing import Any

import casadi
import numpy as np
import torch

from harness.problems import Problem


@cache
def jit_options() -> dict[str, Any]:
    """CasADi's JIT: the step and its reverse derivative compiled to C by the system compiler (the
    one the native kernel uses); about 5x faster than CasADi's interpreter on the CSTR's RK4 step.
    Its files go to a temporary folder of this process's own, removed at exit: by default they are
    written to the working directory and left there when a run is killed."""
    folder = tempfile.mkdtemp(prefix="rmpc-harness-jit-")
    atexit.register(shutil.rmtree, folder, True)
    return {
        "jit": True,
        "compiler": "shell",
        "jit_cleanup": False,
        "jit_options": {"flags": ["-O2"], "verbose": False, "directory": folder + os.sep, "cleanup": False},
    }


def compiled(f: casadi.Function, name: str) -> casadi.Function:
    """``f`` JIT-compiled (the loop over the batch included: a map of a compiled function would still
    pay CasADi's call overhead per column), or as it is, interpreted, where no compiler works."""
    args = f.mx_in()
    try:
        return casadi.Function(name, args, f.call(args), jit_options())
    except RuntimeError:
        return f


class _Mapped:
    """``f`` and its reverse derivative mapped over ``size`` columns, compiled."""

    def __init__(self, step: casadi.Function, size: int) -> None:
        self.size = size
        self.forward = compiled(step.map(size), "bridge_step")
        self.reverse = compiled(step.reverse(1).map(size), "bridge_step_reverse")


@cache
def _mapped(problem_key: str, step: casadi.Function, size: int) -> _Mapped:
    return _Mapped(step, size)


class CasadiStep(torch.autograd.Function):
    """``x_next = f(x, u)`` for a batch ``x (B, n_x)``, ``u (B, n_u)`` through a mapped CasADi call."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, u: torch.Tensor, mapped: _Mapped) -> torch.Tensor:
        b = x.shape[0]
        xs, us = _columns(x, mapped.size), _columns(u, mapped.size)
        out = np.asarray(mapped.forward(xs, us))
        ctx.save_for_backward(x, u)
        ctx.mapped, ctx.cols = mapped, (xs, us, out)
        return torch.from_numpy(out[:, :b].T.copy()).to(x.dtype)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        x, u = ctx.saved_tensors
        xs, us, out = ctx.cols
        adj = _columns(grad, ctx.mapped.size)
        gx, gu = ctx.mapped.reverse(xs, us, out, adj)
        b = x.shape[0]
        as_x = torch.from_numpy(np.asarray(gx)[:, :b].T.copy()).to(x.dtype)
        as_u = torch.from_numpy(np.asarray(gu)[:, :b].T.copy()).to(u.dtype)
        return as_x, as_u, None


def _columns(v: torch.Tensor, size: int) -> np.ndarray:
    """``v (B, n)`` as float64 columns ``(n, size)``, zero-padded beyond B."""
    a = v.detach().to(torch.float64).numpy()
    out = np.zeros((a.shape[1], size))
    out[:, : a.shape[0]] = a.T
    return out


class BridgedProblem:
    """``problem`` whose :meth:`step` on torch tensors is :class:`CasadiStep`; everything else is the
    problem's own (costs and constraints stay torch: a few ops each)."""

    def __init__(self, problem: Problem, batch: int) -> None:
        self._problem = problem
        self._key = str(problem.spec)
        self._batch = batch

    def __getattr__(self, name: str) -> Any:
        return getattr(self._problem, name)

    def step(self, x: Any, u: Any, ops: Any) -> Any:
        if not isinstance(x, torch.Tensor) or x.ndim != 2:
            return self._problem.step(x, u, ops)
        size = max(self._batch, x.shape[0])
        return CasadiStep.apply(x, u, _mapped(self._key, self._problem.casadi_step, size))
