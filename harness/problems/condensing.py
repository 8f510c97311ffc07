"""Condensing a linear model for the closed-form and QP oracles (``lq``, ``double_integrator``)."""

from __future__ import annotations

import numpy as np


def prediction_matrices(a: np.ndarray, b: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi, Gamma)`` with ``[x_1; ...; x_N] = Phi x0 + Gamma [u_0; ...; u_{N-1}]`` for
    ``x+ = A x + B u``: ``Phi (N n_x, n_x)``, ``Gamma (N n_x, N n_u)``."""
    n_x, n_u = b.shape
    powers = [np.linalg.matrix_power(a, i) for i in range(horizon + 1)]
    phi = np.vstack(powers[1:])
    gamma = np.zeros((horizon * n_x, horizon * n_u))
    for i in range(1, horizon + 1):
        for j in range(i):
            gamma[n_x * (i - 1) : n_x * i, n_u * j : n_u * (j + 1)] = powers[i - 1 - j] @ b
    return phi, gamma
