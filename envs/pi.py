"""PI controller axes shared by the benchmarks' baselines (grid cascade, drive current loop)."""
from __future__ import annotations

import numpy as np


class PIAxes:
    """Per-axis PI with a forward-Euler integrator and back-calculation anti-windup."""

    def __init__(self, kp: float, ki: float, limit: float, anti_windup_gain: float, ts_s: float, n: int):
        self.kp, self.ki, self.limit, self.kaw, self.ts = kp, ki, limit, anti_windup_gain, ts_s
        self.integral = np.zeros(n)

    def reset(self) -> None:
        self.integral[:] = 0.0

    def __call__(self, error: np.ndarray) -> np.ndarray:
        unsaturated = self.kp * error + self.integral
        output = np.clip(unsaturated, -self.limit, self.limit)
        # forward Euler: state += Ki e ts, plus back-calculation kaw ts (sat - unsat)
        self.integral += self.ts * (self.ki * error + self.kaw * (output - unsaturated))
        return output
