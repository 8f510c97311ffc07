"""The paper's policy error ``e_N``, shared by training logs, verification and reports."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def control_range(u0_star: Mapping[int, np.ndarray], bounds: np.ndarray | None = None) -> np.ndarray:
    """``u*_max - u*_min`` per control, over all samples and horizons (NaN rows skipped).

    The paper's normalisation, per input. An input whose optimal controls never vary (always
    on one bound, say) has no such span: ``bounds`` (the problem's ``u_max - u_min``) is used
    for it when given, else :class:`ValueError`.
    """
    stacked = np.concatenate([np.asarray(u, dtype=float) for u in u0_star.values()], axis=0)
    with np.errstate(invalid="ignore"):
        span = np.nanmax(stacked, axis=0) - np.nanmin(stacked, axis=0) if len(stacked) else np.nan
    degenerate = ~np.isfinite(span) | (span <= 0)
    if np.any(degenerate):
        if bounds is None:
            raise ValueError("optimal controls have no spread; e_N is undefined")
        span = np.where(degenerate, np.asarray(bounds, dtype=float), span)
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
