"""The paper's policy error ``e_N``, shared by training logs, verification and reports."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def control_range(u0_star: Mapping[int, np.ndarray]) -> np.ndarray:
    """``u*_max - u*_min`` per control, over all samples and horizons (NaN rows skipped)."""
    stacked = np.concatenate([np.asarray(u, dtype=float) for u in u0_star.values()], axis=0)
    span = np.nanmax(stacked, axis=0) - np.nanmin(stacked, axis=0)
    if not np.all(np.isfinite(span)) or np.any(span <= 0):
        raise ValueError("optimal controls have no spread; e_N is undefined")
    return span


def normalised_errors(
    u0_star: Mapping[int, np.ndarray], u_policy: np.ndarray, span: np.ndarray | None = None
) -> dict[int, np.ndarray]:
    """Per horizon N, ``|u0*^N - pi^N| / (u*_max - u*_min)`` per sample (mean over controls).

    ``u0_star[N]`` is ``(S, n_u)`` (NaN where the exact solve failed: those samples are
    dropped, explicitly); ``u_policy`` is ``(S, C, n_u)`` with column ``N-1`` = ``pi^N``.
    """
    span = control_range(u0_star) if span is None else span
    out = {}
    for n, u_star in u0_star.items():
        err = np.abs(np.asarray(u_star) - u_policy[:, n - 1]) / span
        err = err.mean(axis=-1)
        out[n] = err[np.isfinite(err)]
    return out


def policy_error(u0_star: Mapping[int, np.ndarray], u_policy: np.ndarray) -> dict[int, float]:
    """The paper's ``e_N`` for every horizon in ``u0_star``."""
    return {n: float(e.mean()) for n, e in normalised_errors(u0_star, u_policy).items()}
