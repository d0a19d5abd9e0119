"""Reference-frame transforms (docs/benchmarks.md, grid, "Frames").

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


def park_matrices(theta_rad: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T(theta) and its inverse, x_dq0 = T @ x_abc and x_abc = T^-1 @ x_dq0; shapes (..., 3, 3)."""
    angles = np.asarray(theta_rad, dtype=float)[..., None] + _PHASE_SHIFTS
    cos, sin = np.cos(angles), np.sin(angles)
    park = np.empty(angles.shape[:-1] + (3, 3))
    park[..., 0, :] = 2.0 / 3.0 * cos
    park[..., 1, :] = -2.0 / 3.0 * sin
    park[..., 2, :] = 1.0 / 3.0
    inverse = np.empty_like(park)
    inverse[..., :, 0] = cos
    inverse[..., :, 1] = -sin
    inverse[..., :, 2] = 1.0
    return park, inverse


def abc_to_dq0(x_abc: np.ndarray, theta_rad: float | np.ndarray) -> np.ndarray:
    """Park transform of phase quantities (last axis a, b, c) to d, q, 0."""
    park, _ = park_matrices(theta_rad)
    return np.einsum("...ij,...j->...i", park, np.asarray(x_abc, dtype=float))


def dq0_to_abc(x_dq0: np.ndarray, theta_rad: float | np.ndarray) -> np.ndarray:
    """Inverse Park transform of d, q, 0 quantities back to phases a, b, c."""
    _, inverse = park_matrices(theta_rad)
    return np.einsum("...ij,...j->...i", inverse, np.asarray(x_dq0, dtype=float))
