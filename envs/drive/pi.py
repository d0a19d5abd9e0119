"""Drive PI baseline: dq current PI by the symmetrical optimum with back-EMF decoupling.

gym-electric-motor 3.0.3 ships a controller package (gem_controllers) whose PI current stage
designs the same gains (Kp = L / (a tau), Ki = Kp / (a^2 tau), a = 4) plus an EMF feedforward,
but it does not run here: it fails to import without the separate control_block_diagram package,
and it only runs on the dq-action env after patches. These few lines replace it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.drive.plant import DriveParams
from envs.pi import PIAxes


@dataclass(frozen=True)
class SymmetricalOptimum:
    """Design parameter a and the loop's small time constant tau [s] (one sampling period)."""

    a: float = 4.0
    tau_s: float = 1e-4

    @property
    def reset_time_s(self) -> float:
        """T_n = a^2 tau [s]."""
        return self.a**2 * self.tau_s

    def gains(self, inductance_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Kp = L / (a tau) [V/A] and Ki = Kp / T_n [V/(A s)] per axis."""
        kp = np.asarray(inductance_h, dtype=float) / (self.a * self.tau_s)
        return kp, kp / self.reset_time_s


class DrivePI:
    """dq current PI on the plain `DriveEnv` observation [i_dq/i_lim, i*_dq/i_lim] -> dq action.

    u_dq = PI(i* - i) + back-EMF feedforward [-w_el L_q i_q, w_el (L_d i_d + psi_p)], limited per
    axis to the converter's +-u_supply/2 and returned normalised to [-1, 1]. The feedforward uses
    the electrical speed of the constant-speed load: the speed is a fixed operating point of this
    benchmark and the observation does not carry it.
    Anti-windup: back-calculation on the limited total voltage with gain `anti_windup_gain` [1/s];
    by default 1/T_n, the textbook tracking time constant of a PI (T_t = T_n).
    """

    def __init__(self, params: DriveParams = DriveParams(), design: SymmetricalOptimum | None = None,
                 anti_windup_gain: float | None = None):
        self.params = params
        self.design = design or SymmetricalOptimum(tau_s=params.ts_s)
        self.kp, self.ki = self.design.gains(np.array([params.l_d_h, params.l_q_h]))
        self.anti_windup_gain = 1.0 / self.design.reset_time_s if anti_windup_gain is None else anti_windup_gain
        # PIAxes broadcasts, so the per-axis gains [d, q] go in as arrays
        self.current_loop = PIAxes(self.kp, self.ki, params.u_action, self.anti_windup_gain, params.ts_s, 2)

    def reset(self) -> None:
        self.current_loop.reset()

    def feedforward_v(self, i_dq: np.ndarray) -> np.ndarray:
        """Back-EMF decoupling voltages [V] for the currents `i_dq` [A]."""
        p = self.params
        return p.omega_el * np.array([-p.l_q_h * i_dq[1], p.l_d_h * i_dq[0] + p.psi_p_wb])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=float)
        i_lim = self.params.i_lim
        i_dq, i_ref_dq = obs[0:2] * i_lim, obs[2:4] * i_lim
        feedforward = self.feedforward_v(i_dq)
        # The limit applies to PI output + feedforward, and the anti-windup must see that sum: carry
        # the feedforward in the integrator state for this call (PIAxes output = Kp e + integral).
        self.current_loop.integral += feedforward
        u_dq = self.current_loop(i_ref_dq - i_dq)
        self.current_loop.integral -= feedforward
        return u_dq / self.params.u_action
