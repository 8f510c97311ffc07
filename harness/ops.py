"""Small math namespaces so a problem's dynamics and cost are written once.

A problem's ``step`` and ``utility`` take an ``ops`` argument and only use the
functions below, so the same source runs on numpy arrays (simulation, checks),
CasADi SX (exact solvers, code generation) and torch tensors (training).

Vectors are split into components with ``ops.split`` and rebuilt with
``ops.join``; numpy and torch work on batches with the state on the last axis,
CasADi on single column vectors.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import casadi
import numpy as np


@dataclass(frozen=True)
class Ops:
    name: str
    sin: Callable
    cos: Callable
    tan: Callable
    atan: Callable
    exp: Callable
    sqrt: Callable
    tanh: Callable
    abs: Callable
    sign: Callable
    where: Callable
    split: Callable[[Any], list]
    join: Callable[[Sequence], Any]
    matvec: Callable[[np.ndarray, Any], Any]


numpy_ops = Ops(
    name="numpy",
    sin=np.sin,
    cos=np.cos,
    tan=np.tan,
    atan=np.arctan,
    exp=np.exp,
    sqrt=np.sqrt,
    tanh=np.tanh,
    abs=np.abs,
    sign=np.sign,
    where=np.where,
    split=lambda v: [v[..., i] for i in range(v.shape[-1])],
    join=lambda parts: np.stack(np.broadcast_arrays(*parts), axis=-1),
    matvec=lambda a, v: v @ np.asarray(a).T,
)

casadi_ops = Ops(
    name="casadi",
    sin=casadi.sin,
    cos=casadi.cos,
    tan=casadi.tan,
    atan=casadi.atan,
    exp=casadi.exp,
    sqrt=casadi.sqrt,
    tanh=casadi.tanh,
    abs=casadi.fabs,
    sign=casadi.sign,
    where=casadi.if_else,
    split=lambda v: [v[i] for i in range(v.shape[0])],
    join=lambda parts: casadi.vertcat(*parts),
    matvec=lambda a, v: casadi.mtimes(casadi.DM(a), v),
)


def _torch_ops(torch: ModuleType) -> Ops:
    def join(parts: Sequence) -> Any:
        return torch.stack(torch.broadcast_tensors(*parts), dim=-1)

    def matvec(a: np.ndarray, v: Any) -> Any:
        return v @ torch.as_tensor(np.asarray(a).T, dtype=v.dtype, device=v.device)

    return Ops(
        name="torch",
        sin=torch.sin,
        cos=torch.cos,
        tan=torch.tan,
        atan=torch.atan,
        exp=torch.exp,
        sqrt=torch.sqrt,
        tanh=torch.tanh,
        abs=torch.abs,
        sign=torch.sign,
        where=torch.where,
        split=lambda v: [v[..., i] for i in range(v.shape[-1])],
        join=join,
        matvec=matvec,
    )


def torch_ops() -> Ops:
    """The torch namespace; imported lazily so solvers never pay for torch."""
    import torch

    return _torch_ops(torch)
