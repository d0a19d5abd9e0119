"""Load resistance sources for the grid plant (docs/benchmarks.md, grid, "Load process").

A source yields the load resistance R_load [Ohm] for each coming plant step; it is balanced (one
value for all three phases). `reset(rng)` starts a new episode, `next_ohm()` returns the value for
the step about to be simulated and advances.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import pandas as pd

from envs.errors import InputError


class LoadSource(Protocol):
    def reset(self, rng: np.random.Generator) -> None: ...

    def next_ohm(self) -> float: ...


@dataclass
class LoadProcessParams:
    """Ornstein-Uhlenbeck (Vasicek) load process with random steps and drifts; dt = ts."""

    dt_s: float = 1e-4
    speed: float = 800.0             # lambda [1/s]
    volatility: float = 40.0         # sigma [Ohm/sqrt(s)]
    mean_low_ohm: float = -10.0      # eta ~ U(low, high) at reset
    mean_high_ohm: float = 200.0
    event_probability: float = 0.002
    lower_limit_ohm: float = 14.0
    upper_limit_ohm: float = 200.0
    offset_std_ohm: float = 2.0      # event clip bound: 14 + max(N(0, 2^2), 0)


class LoadProcess:
    """Seeded OU load process: drift towards eta, Gaussian diffusion, rare random step/drift events.

    Start value and mean are one draw eta ~ U(-10, 200) at every reset (the process starts at its
    mean). Means below the 14 Ohm limit pile up at the limit on purpose (high power demand).
    """

    def __init__(self, params: LoadProcessParams | None = None):
        self.params = params or LoadProcessParams()
        self._rng = np.random.default_rng(0)
        self.reset(self._rng)

    def reset(self, rng: np.random.Generator) -> None:
        p = self.params
        self._rng = rng
        self.mean_ohm = float(rng.uniform(p.mean_low_ohm, p.mean_high_ohm))
        self.value_ohm = self.mean_ohm
        self.speed = p.speed
        self.volatility = p.volatility
        self.lower_ohm = p.lower_limit_ohm

    def next_ohm(self) -> float:
        p, rng = self.params, self._rng
        output = min(max(self.value_ohm, self.lower_ohm), p.upper_limit_ohm)
        if rng.random() < p.event_probability:
            self.mean_ohm = float(rng.integers(-10, 200))
            self.volatility = float(rng.integers(1, 151))
            self.speed = float(rng.integers(10, 1201))
            if rng.random() < 0.5:  # step: jump to the new mean
                self.value_ohm = self.mean_ohm
                self.lower_ohm = p.lower_limit_ohm + max(rng.normal(0.0, p.offset_std_ohm), 0.0)
            else:  # drift: slow approach to the new mean
                self.speed = float(rng.integers(10, 100))
        # Euler-Maruyama step of dX = lambda (eta - X) dt + sigma dW
        self.value_ohm += (self.speed * (self.mean_ohm - self.value_ohm) * p.dt_s
                           + self.volatility * math.sqrt(p.dt_s) * rng.standard_normal())
        return output

    def sample_profile(self, steps: int, seed: int) -> np.ndarray:
        """`steps` consecutive values from a fresh reset with `seed` (a reproducible profile)."""
        self.reset(np.random.default_rng(seed))
        return np.array([self.next_ohm() for _ in range(steps)])


class ProfileLoad:
    """Replays a fixed profile, one value per step from the episode start; holds the last value."""

    def __init__(self, r_load_ohm: np.ndarray):
        values = np.asarray(r_load_ohm, dtype=float)
        check_resistances(values, "load profile")
        self.values_ohm = values
        self._k = 0

    def reset(self, rng: np.random.Generator) -> None:
        self._k = 0

    def next_ohm(self) -> float:
        value = self.values_ohm[min(self._k, len(self.values_ohm) - 1)]
        self._k += 1
        return float(value)


class ConstantLoad(ProfileLoad):
    def __init__(self, r_load_ohm: float):
        super().__init__(np.array([r_load_ohm]))


# The plant's closed-form ZOH (envs.grid.plant) needs cosh(q ts) with q ~ 1 / (2 R C): it overflows
# below about 7.1e-3 Ohm (measured; |q ts| > 710) and matches scipy's expm to 1e-12 down to there.
# 0.01 Ohm (a short circuit for a 120 V inverter) keeps a margin; no upper limit is needed (1e308 Ohm works).
MIN_LOAD_OHM = 0.01


def check_resistances(r_load_ohm: np.ndarray | float, what: str) -> None:
    if isinstance(r_load_ohm, float) and MIN_LOAD_OHM <= r_load_ohm < math.inf:
        return  # the per-step hot path
    values = np.asarray(r_load_ohm, dtype=float)
    if values.size == 0:
        raise InputError(f"{what}: no resistance values")
    bad = ~np.isfinite(values) | (values < MIN_LOAD_OHM)
    if bad.any():
        first = values.ravel()[np.flatnonzero(bad.ravel())[0]]
        raise InputError(f"{what}: load resistance must be a finite value >= {MIN_LOAD_OHM} Ohm "
                         f"(the plant's closed form overflows below ~0.007 Ohm), got {first}")


def read_load_profile(path: str | Path) -> np.ndarray:
    """Read a `step,r_load_ohm` CSV (steps 0, 1, 2, ...) into an array of resistances [Ohm]."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"load profile {path}: no such file")
    try:
        frame = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise InputError(f"load profile {path}: not a readable CSV ({exc})") from None
    if list(frame.columns) != ["step", "r_load_ohm"]:
        got = ','.join(map(str, frame.columns))
        raise InputError(f"load profile {path}: expected columns 'step,r_load_ohm', got {got}")
    if len(frame) == 0:
        raise InputError(f"load profile {path}: no rows")
    steps = pd.to_numeric(frame["step"], errors="coerce")
    values = pd.to_numeric(frame["r_load_ohm"], errors="coerce").to_numpy(dtype=float)
    if steps.isna().any() or not np.array_equal(steps.to_numpy(), np.arange(len(frame))):
        raise InputError(f"load profile {path}: column 'step' must count 0, 1, 2, ... without gaps")
    check_resistances(values, f"load profile {path}")
    return values

