"""The policy contract every backend implements, learned or exact.

``controls(x0, ref)`` takes ``x0 (B, n_x)`` and ``ref (B, C, n_r)`` and returns
``(B, C, n_u)`` where column ``c-1`` approximates ``u0*^c(x0, r_1..r_c)``, the first
optimal control of the c-step problem. A recurrent (anytime) policy fills every
column in one pass; a fixed-horizon one may only answer for its own horizon.

A policy whose columns cost work each (exact MPC, a bank of networks) may declare
``column_selective = True`` and accept ``controls(x0, ref, cycles=[...])``: it then needs to
fill only the listed cycle counts (the other columns may be NaN). Callers that use few columns
(the closed loop uses one per step) go through :func:`checked_controls` with ``cycles``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from harness.errors import HarnessError
from harness.problems import Problem


class PolicyError(HarnessError):
    """A policy spec, file or input that cannot be used (the CLI exits 2)."""


@runtime_checkable
class Policy(Protocol):
    name: str
    #: the problem it controls (its ``spec["name"]`` is checked against datasets)
    problem: Problem
    #: the largest number of cycles (horizon) it can answer for
    max_cycles: int

    def controls(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray: ...


def check_inputs(policy: Policy, x0: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape and finiteness checks every backend shares; returns float64 arrays."""
    pb = policy.problem
    x0 = np.asarray(x0, dtype=float)
    ref = np.asarray(ref, dtype=float)
    if x0.ndim != 2 or x0.shape[1] != pb.n_x:
        raise PolicyError(f"x0 must have shape (B, {pb.n_x}), got {x0.shape}")
    if ref.ndim == 2 and pb.n_r == 1:
        ref = ref[..., None]
    if ref.ndim != 3 or ref.shape[0] != x0.shape[0] or ref.shape[2] != pb.n_r:
        raise PolicyError(f"ref must have shape ({x0.shape[0]}, C, {pb.n_r}), got {ref.shape}")
    if ref.shape[1] < 1 or ref.shape[1] > policy.max_cycles:
        raise PolicyError(
            f"{policy.name} answers for 1..{policy.max_cycles} cycles, asked for {ref.shape[1]}"
        )
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(ref))):
        raise PolicyError("x0 and ref must be finite (got NaN or inf)")
    return x0, ref


def to_bounds(policy: Policy, u: np.ndarray) -> np.ndarray:
    """float64 controls clipped to ``[u_min, u_max]``.

    A float32 network's ``u_max * tanh(.)`` saturates at float32(u_max), which for 0.2 is
    0.2000000030: above the bound by 3e-9. The clip removes exactly that rounding.
    """
    return np.clip(np.asarray(u, dtype=float), policy.problem.u_min, policy.problem.u_max)


def ask(policy: Policy, x0: np.ndarray, ref: np.ndarray, cycles: list[int] | None = None) -> np.ndarray:
    """``policy.controls``, with ``cycles`` passed on when the policy is column-selective (the
    one place that decides; unchecked: see :func:`checked_controls`)."""
    if cycles is not None and getattr(policy, "column_selective", False):
        return policy.controls(x0, ref, cycles=cycles)
    return policy.controls(x0, ref)


def checked_controls(
    policy: Policy, x0: np.ndarray, ref: np.ndarray, cycles: list[int] | None = None
) -> np.ndarray:
    """``policy.controls`` held to the contract, for every backend in one place.

    ``cycles``: the columns the caller will use (None: all); passed on to a
    ``column_selective`` policy, which may leave the others NaN.

    The answer must be a real array of exactly ``(B, C, n_u)``; NaN is allowed (a missing
    answer), anything else is a :class:`PolicyError` naming the policy, and so is an exception
    the policy's own code raised (a one-line message, not a traceback).
    """
    from harness.errors import HarnessError

    batch, columns = np.shape(x0)[0], np.shape(ref)[1]
    try:
        u = ask(policy, x0, ref, cycles)
    except HarnessError:
        raise
    except Exception as err:  # a policy's own code: report it as the policy's failure
        raise PolicyError(f"policy {policy.name!r} raised {type(err).__name__}: {err}") from None
    expected = (batch, columns, policy.problem.n_u)
    try:
        arr = np.asarray(u)
    except Exception:  # noqa: BLE001 - a ragged or odd object is not an array of controls
        arr = None
    if arr is None or arr.dtype.kind not in "fiu" or arr.shape != expected:
        got = (
            "None"
            if u is None
            else f"{type(u).__name__} {getattr(arr, 'shape', '?')} {getattr(arr, 'dtype', '')}"
        )
        raise PolicyError(
            f"policy {policy.name!r} returned {got.strip()}; expected a real array of shape {expected}"
        )
    return arr.astype(float, copy=False)
