"""Reference-frame transforms (SPEC section 2, "Phase bookkeeping").

One convention everywhere: amplitude-invariant Park transform with d aligned with phase a,
    d = 2/3 sum_k cos(th - 2 pi k/3) x_k
    q = -2/3 sum_k sin(th - 2 pi k/3) x_k
    0 = 1/3 sum_k x_k
The last axis of every array holds the three components (abc or dq0); leading axes broadcast
against the angle `theta_rad`.
"""
from __future__ import annotations

import numpy as np

_PHASE_SHIFTS = np.array([0.0, -2.0 * np.pi / 3.0, 2.0 * np.pi / 3.0])


def park_matrix(theta_rad: float | np.ndarray) -> np.ndarray:
    """Matrix T(theta) with x_dq0 = T @ x_abc; shape (..., 3, 3)."""
    angles = np.asarray(theta_rad, dtype=float)[..., None] + _PHASE_SHIFTS
    rows = [2.0 / 3.0 * np.cos(angles), -2.0 / 3.0 * np.sin(angles), np.full_like(angles, 1.0 / 3.0)]
    return np.stack(rows, axis=-2)


def inverse_park_matrix(theta_rad: float | np.ndarray) -> np.ndarray:
    """Matrix T^-1(theta) with x_abc = T^-1 @ x_dq0; shape (..., 3, 3)."""
    angles = np.asarray(theta_rad, dtype=float)[..., None] + _PHASE_SHIFTS
    columns = [np.cos(angles), -np.sin(angles), np.ones_like(angles)]
    return np.stack(columns, axis=-1)


def abc_to_dq0(x_abc: np.ndarray, theta_rad: float | np.ndarray) -> np.ndarray:
    """Park transform of phase quantities (last axis a, b, c) to d, q, 0."""
    return np.einsum("...ij,...j->...i", park_matrix(theta_rad), np.asarray(x_abc, dtype=float))


def dq0_to_abc(x_dq0: np.ndarray, theta_rad: float | np.ndarray) -> np.ndarray:
    """Inverse Park transform of d, q, 0 quantities back to phases a, b, c."""
    return np.einsum("...ij,...j->...i", inverse_park_matrix(theta_rad), np.asarray(x_dq0, dtype=float))
