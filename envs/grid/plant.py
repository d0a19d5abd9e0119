"""Grid plant physics: inverter + LC filter + resistive load in the abc frame (docs/benchmarks.md, grid).

`GridPlant` knows volts, amperes and modulation only; the RL-facing env is `envs.grid.env.GridEnv`.
"""
from __future__ import annotations

import cmath
import functools
import math
from dataclasses import dataclass

import numpy as np

from envs.grid.load import check_resistances


@dataclass(frozen=True)
class GridParams:
    inductance_h: float = 2.3e-3
    r_filter_ohm: float = 0.4
    capacitance_f: float = 10e-6
    r_capacitor_ohm: float = 1e-7
    v_dc: float = 600.0
    v_nom: float = 120.0 * math.sqrt(2.0)   # peak phase voltage, also the d reference
    f_hz: float = 60.0
    ts_s: float = 1e-4
    i_nom: float = 12.0                      # random initial current range
    i_lim: float = 16.0                      # current normalisation
    v_lim: float = 285.0                     # voltage normalisation
    noise_std_v: float = 0.4                 # measurement noise (standard deviation) on voltages


def _zoh_coefficients(r, p: GridParams, xp):
    """Phi and Gamma entries of one phase, written once for two backends.

    `xp` is `cmath` (a python float r: one balanced load, the single-env hot path) or `numpy`
    (an array r: a batch). The closed form expm(A t) = e^{s t} [cosh(q t) I + sinh(q t)/q (A - s I)],
    s = tr(A)/2, q = sqrt(s^2 - det A), is evaluated in complex arithmetic so that the
    oscillating (q imaginary) and the overdamped case need no branch.
    """
    L, C, rc, t = p.inductance_h, p.capacitance_f, p.r_capacitor_ohm, p.ts_s
    a11 = -(p.r_filter_ohm + r * rc / (r + rc)) / L
    a12 = -r / ((r + rc) * L)
    a21 = r / ((r + rc) * C)
    a22 = -1.0 / ((r + rc) * C)
    s = 0.5 * (a11 + a22)
    det = a11 * a22 - a12 * a21
    q = xp.sqrt(s * s - det + 0j)
    q = q + (q == 0) * 1e-300  # sinh(q t)/q -> t as q -> 0
    c = xp.cosh(q * t).real
    sh = (xp.sinh(q * t) / q).real
    e = xp.exp(s * t + 0j).real
    phi00, phi01 = e * (c + sh * (a11 - s)), e * sh * a12
    phi10, phi11 = e * sh * a21, e * (c + sh * (a22 - s))
    # Gamma = A^-1 (Phi - I) B with B = [v_DC / (2 L), 0]
    b1 = p.v_dc / (2.0 * L)
    gamma0 = (a22 * (phi00 - 1.0) - a12 * phi10) * b1 / det
    gamma1 = (-a21 * (phi00 - 1.0) + a11 * phi10) * b1 / det
    return phi00, phi01, phi10, phi11, gamma0, gamma1


@functools.lru_cache(maxsize=4096)
def _phase_coefficients(r_load_ohm: float, p: GridParams) -> tuple[float, ...]:
    """_zoh_coefficients of one load in python floats (cmath), cached: a load holds for many steps.
    The batched plant takes each env's coefficients from here too, so a batch computes exactly
    what its envs compute alone (numpy's complex functions round differently from cmath's)."""
    return _zoh_coefficients(r_load_ohm, p, cmath)


def zoh_discretise(r_load_ohm: np.ndarray | float, p: GridParams = GridParams()) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of one phase for load resistances `r_load_ohm`.

    Continuous model per phase, state x = [i, v], input m (modulation):
        L di/dt = m v_DC/2 - R_f i - v_n,   C dv/dt = i - v_n/R,   v_n = R (v + R_c i)/(R + R_c)
    Returns Phi (..., 2, 2) and Gamma (..., 2) with x+ = Phi x + Gamma m.
    """
    phi00, phi01, phi10, phi11, gamma0, gamma1 = _zoh_coefficients(np.asarray(r_load_ohm, dtype=float), p, np)
    phi = np.stack([np.stack([phi00, phi01], -1), np.stack([phi10, phi11], -1)], -2)
    return phi, np.stack([gamma0, gamma1], -1)


class GridPlant:
    """Three decoupled single-phase LC filters with resistive loads, batched over environments.

    State arrays have shape batch_shape + (3,) in the abc frame: inductor currents [A] and
    capacitor voltages [V]. `step` applies the modulation `m_abc` (in [-1, 1], phase voltage
    m v_DC/2) for one sampling period ts with the load `r_load_ohm` held over the step.
    """

    def __init__(self, params: GridParams = GridParams(), batch_shape: tuple[int, ...] = ()):
        self.params = params
        self.batch_shape = tuple(batch_shape)
        self.i_abc = np.zeros(self.batch_shape + (3,))
        self.v_abc = np.zeros(self.batch_shape + (3,))

    def reset(self, i_abc: np.ndarray | None = None, v_abc: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        shape = self.batch_shape + (3,)
        self.i_abc = np.broadcast_to(np.zeros(shape) if i_abc is None else np.asarray(i_abc, float), shape).copy()
        self.v_abc = np.broadcast_to(np.zeros(shape) if v_abc is None else np.asarray(v_abc, float), shape).copy()
        return self.i_abc.copy(), self.v_abc.copy()

    def step(self, m_abc: np.ndarray, r_load_ohm: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        check_resistances(r_load_ohm, "GridPlant.step")
        if isinstance(r_load_ohm, (float, int)):
            coefficients = _phase_coefficients(float(r_load_ohm), self.params)
        else:
            r = np.asarray(r_load_ohm, dtype=float)
            table = np.array([_phase_coefficients(value, self.params) for value in r.ravel().tolist()])
            coefficients = tuple(column.reshape(r.shape) for column in table.T)
        phi00, phi01, phi10, phi11, gamma0, gamma1 = coefficients
        i, v = self.i_abc, self.v_abc
        # x+ = Phi x + Gamma m, per phase
        self.i_abc = phi00 * i + phi01 * v + gamma0 * m_abc
        self.v_abc = phi10 * i + phi11 * v + gamma1 * m_abc
        return self.i_abc.copy(), self.v_abc.copy()

