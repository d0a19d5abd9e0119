"""Grid PI baseline: cascade dq0 PI (docs/benchmarks.md, grid baseline)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.grid.plant import GridParams
from envs.pi import PIAxes


@dataclass(frozen=True)
class GridPIGains:
    """The authors' tuned gains: voltage loop V -> A, current loop A -> modulation."""

    voltage_kp: float = 0.0
    voltage_ki: float = 182.0
    current_kp: float = 0.0308
    current_ki: float = 13.3584
    current_limit_a: float = 160.0     # per-axis dq0 limit of the current setpoint
    modulation_limit: float = 1.0
    anti_windup_gain: float = 1.0      # back-calculation gain [1/s]


class GridCascadePI:
    """Outer voltage PI (V -> current setpoint A), inner current PI (A -> dq0 modulation).

    Works on the plain `GridEnv` observation [i/i_lim, v/v_lim, v*/v_lim] (dq0, normalised) and
    returns the dq0 modulation; the env transforms it to abc with the observation's angle.
    """

    def __init__(self, gains: GridPIGains = GridPIGains(), params: GridParams = GridParams()):
        self.gains, self.params = gains, params
        self.voltage_loop = PIAxes(gains.voltage_kp, gains.voltage_ki, gains.current_limit_a,
                                   gains.anti_windup_gain, params.ts_s, 3)
        self.current_loop = PIAxes(gains.current_kp, gains.current_ki, gains.modulation_limit,
                                   gains.anti_windup_gain, params.ts_s, 3)

    def reset(self) -> None:
        self.voltage_loop.reset()
        self.current_loop.reset()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        p = self.params
        i_dq0, v_dq0, v_ref_dq0 = obs[0:3] * p.i_lim, obs[3:6] * p.v_lim, obs[6:9] * p.v_lim
        i_ref_dq0 = self.voltage_loop(v_ref_dq0 - v_dq0)
        return self.current_loop(i_ref_dq0 - i_dq0)
