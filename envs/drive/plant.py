"""The drive plant solved exactly: a PMSM's dq currents at constant speed, batched over envs.

`DrivePlant` reproduces what gym-electric-motor's (GEM's) current-control env of this benchmark
does between an action and the next observation, with the ODE solved in closed form instead of by
GEM's adaptive solver. Step k (0-based; theta_k = k w ts is the electrical rotor angle at its start,
GEM's `epsilon`, with w = p Omega the electrical speed of the constant-speed load):

1. the agent's dq action a_k in [-1, 1]^2 (1 = u_dc / 2) goes to abc with the angle advanced by
   1.5 steps, m_k = T32 R(theta_k + 1.5 w ts) a_k: GEM's `DqToAbcActionProcessor` aims at the
   middle of the step the action acts in (0.5) and adds one step for the dead time (1);
2. dead time (GEM's `DeadTimeProcessor(steps=1)`): step k applies m_{k-1}, zeros at k = 0;
3. B6 bridge (GEM's `ContB6BridgeConverter`, dynamically averaged): each half bridge's duty cycle
   (m + 1)/2 is clipped to [0, 1], so each phase voltage is limited to +-u_dc/2 on its own; the dq
   box of the action is not the limit (a dq vector longer than 1 saturates some phase);
4. the applied voltage in dq, u_k = R(-theta_k) T23 u_abc, with the angle at the START of the step,
   is held over the whole step: GEM integrates its ODE with a constant dq voltage. (A physical
   bridge holds abc constant and the dq voltage turns by w ts over the step; reproducing GEM is
   the point here.) Without saturation u_k = (u_dc/2) R(0.5 w ts) a_{k-1};
5. the currents at the end of the step, exactly (below), observed normalised by i_lim.

Currents at constant speed (rotor frame, d along the magnet flux):
    l_d di_d/dt = u_d - r_s i_d + w l_q i_q
    l_q di_q/dt = u_q - r_s i_q - w l_d i_d - w psi_p
i.e. di/dt = A i + B (u + e) with
    A = [[-r_s/l_d, w l_q/l_d], [-w l_d/l_q, -r_s/l_q]],  B = diag(1/l_d, 1/l_q),  e = [0, -w psi_p],
linear with the back-EMF e as an affine input and the cross-coupling in A. With u + e constant
over the step the solution is exact:
    i_{k+1} = Phi i_k + Gamma (u_k + e),  Phi = e^{A ts},  Gamma = int_0^ts e^{A s} ds B = A^-1 (Phi - I) B
(equivalently expm([[A, B], [0, 0]] ts) = [[Phi, Gamma], [0, I]]). For a 2x2 A, Cayley-Hamilton
gives (A - sI)^2 = q^2 I with s = tr(A)/2, q = sqrt(s^2 - det A), hence
    e^{At} = e^{st} [cosh(qt) I + sinh(qt)/q (A - sI)],
with q imaginary at the benchmark's speed (the currents rotate, |q| ~ w) and real at standstill;
complex arithmetic covers both. A is invertible for r_s > 0 (det A = r_s^2/(l_d l_q) + w^2).

The current limit: GEM's env is built without constraints, and then GEM does nothing at i_lim:
no clipping, no termination, no penalty. i_lim is the normalisation only; the currents can exceed
it (nothing in the model saturates) and the normalised observation then exceeds 1.

References and reward, as GEM's reference generator and reward of this benchmark: reference row j
of the episode's table is active during steps [j, j + 1) * block_steps (the last row holds); step k
is scored against the reference active during it, and the observation after step k shows the one
step k + 1 will be scored against. Task reward r = -1/2 sum_{d,q} sqrt(|i*_p - i_p| / i_lim).

All math is in pure functions over trailing axes (a single env is batch shape ()), written out per
component (`components`), not as matmul: BLAS kernels round a vector and a batch differently, and
a batch must equal its envs run one by one, bit for bit.
"""
from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from envs.errors import InputError
from envs.plant import clip_unit


@dataclass(frozen=True)
class DriveParams:
    """Motor, converter and operating point; SI units (A, V, H, Wb, rad/s, s)."""

    r_s_ohm: float = 15e-3
    l_d_h: float = 0.37e-3
    l_q_h: float = 1.2e-3
    psi_p_wb: float = 65.6e-3
    pole_pairs: int = 3
    j_rotor_kg_m2: float = 0.06
    i_lim: float = 160.0 * 1.41                    # current limit, also the normalisation [A]
    omega_lim: float = 12_000 * 2.0 * math.pi / 60.0   # mechanical speed limit [rad/s]
    u_lim: float = 450.0                           # GEM scales observed phase/dq voltages by u_lim / 2
    nominal_fraction: float = 0.7                  # nominal values = 0.7 x limits
    u_supply: float = 400.0                        # DC link [V]; a dq action of 1 is u_supply / 2
    speed_rpm: float = 1000.0                      # constant-speed load
    ts_s: float = 1e-4

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            # no magnet and standstill are valid operating points; everything else must be positive
            may_be_zero = field.name in ("psi_p_wb", "speed_rpm")
            if not (math.isfinite(value) and (value >= 0.0 if may_be_zero else value > 0.0)):
                raise InputError(f"DriveParams.{field.name} = {value!r} must be finite and "
                                 f"{'>= 0' if may_be_zero else '> 0'}")

    @property
    def omega_mech(self) -> float:
        """Mechanical angular speed of the constant-speed load [rad/s]."""
        return self.speed_rpm * 2.0 * math.pi / 60.0

    @property
    def omega_el(self) -> float:
        """Electrical angular speed [rad/s]."""
        return self.pole_pairs * self.omega_mech

    @property
    def u_action(self) -> float:
        """Voltage of a unit dq action [V] (half the DC link: the B6 bridge's phase voltage range)."""
        return self.u_supply / 2.0


# --- exact discretisation ---------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ZeroOrderHold:
    """One step of the dq current equations: i+ = phi i + gamma (u + emf_v), i [A], u [V]."""

    phi: np.ndarray      # (2, 2)
    gamma: np.ndarray    # (2, 2) [A/V]
    emf_v: np.ndarray    # (2,) back-EMF as an input voltage, [0, -w psi_p] [V]


def dq_system(p: DriveParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A [1/s], B [1/H] and the back-EMF input e [V] of di/dt = A i + B (u + e) at the load's speed."""
    w = p.omega_el
    a = np.array([[-p.r_s_ohm / p.l_d_h, w * p.l_q_h / p.l_d_h],
                  [-w * p.l_d_h / p.l_q_h, -p.r_s_ohm / p.l_q_h]])
    return a, np.diag([1.0 / p.l_d_h, 1.0 / p.l_q_h]), np.array([0.0, -w * p.psi_p_wb])


def expm_2x2(a: np.ndarray, t_s: float) -> np.ndarray:
    """e^{A t} of a real 2x2 matrix by Cayley-Hamilton: e^{st} [cosh(qt) I + sinh(qt)/q (A - sI)]."""
    s = 0.5 * (a[0, 0] + a[1, 1])
    q = cmath.sqrt(s * s - (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]))
    sinh_over_q = t_s if q == 0 else cmath.sinh(q * t_s) / q     # its limit as q -> 0 (repeated eigenvalue)
    cosh = cmath.cosh(q * t_s).real
    return math.exp(s * t_s) * (cosh * np.eye(2) + sinh_over_q.real * (a - s * np.eye(2)))


def zoh_discretise(p: DriveParams) -> ZeroOrderHold:
    """The exact one-step solution for a dq voltage held over ts (module docstring)."""
    a, b, emf_v = dq_system(p)
    phi = expm_2x2(a, p.ts_s)
    return ZeroOrderHold(phi=phi, gamma=np.linalg.solve(a, (phi - np.eye(2)) @ b), emf_v=emf_v)


# --- frames, bridge and one step, over trailing axes ------------------------------------------

_HALF_SQRT3 = 0.5 * math.sqrt(3.0)


def components(x: np.ndarray) -> list[float] | np.ndarray:
    """The components along the last axis: Python floats for one env (x is 1-d), arrays over the
    batch otherwise. One code path then runs a single env at scalar speed (numpy's per-call cost
    on 2-vectors is ~20x the arithmetic) and a batch vectorised, with the same IEEE operations."""
    return x.tolist() if x.ndim == 1 else x.T


def from_components(*values) -> np.ndarray:
    """The inverse of `components`: the values stacked along a new last axis."""
    return np.array(values).T


def dq_to_abc(x_dq: np.ndarray, theta_rad: float) -> np.ndarray:
    """(..., 2) -> (..., 3): rotation to alpha-beta by theta, then the inverse Clarke transform
    (GEM's `q` then `t_32`; d along phase a at theta = 0, no zero sequence)."""
    d, q = components(x_dq)
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    alpha, beta = c * d - s * q, s * d + c * q
    return from_components(alpha, -0.5 * alpha + _HALF_SQRT3 * beta, -0.5 * alpha - _HALF_SQRT3 * beta)


def abc_to_dq(x_abc: np.ndarray, theta_rad: float) -> np.ndarray:
    """(..., 3) -> (..., 2): amplitude-invariant Clarke transform, then rotation by -theta
    (GEM's `t_23` then `q_inv`); the zero sequence drops out."""
    a, b, c_ = components(x_abc)
    alpha, beta = 2.0 / 3.0 * (a - 0.5 * b - 0.5 * c_), 2.0 / 3.0 * _HALF_SQRT3 * (b - c_)
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return from_components(c * alpha + s * beta, -s * alpha + c * beta)


def bridge_phase_voltages(m_abc: np.ndarray, u_supply_v: float) -> np.ndarray:
    """Phase voltages [V] of the averaged B6 bridge for abc actions m: each phase clipped to +-u_dc/2."""
    return clip_unit(m_abc) * (0.5 * u_supply_v)


def zoh_step(i_dq: np.ndarray, u_dq: np.ndarray, zoh: ZeroOrderHold) -> np.ndarray:
    """i_{k+1} = Phi i_k + Gamma (u_k + e) [A] for currents i_dq [A] and voltages u_dq [V], (..., 2)."""
    (p00, p01), (p10, p11) = zoh.phi.tolist()
    (g00, g01), (g10, g11) = zoh.gamma.tolist()
    e_d, e_q = zoh.emf_v.tolist()
    i_d, i_q = components(i_dq)
    u_d, u_q = components(u_dq)
    u_d, u_q = u_d + e_d, u_q + e_q
    return from_components(p00 * i_d + p01 * i_q + g00 * u_d + g01 * u_q,
                           p10 * i_d + p11 * i_q + g10 * u_d + g11 * u_q)


def current_tracking_reward(i_ref_dq: np.ndarray, i_dq: np.ndarray, gamma: float) -> np.ndarray:
    """Mean root error r_i = -(1 - gamma)/2 sum_{d,q} sqrt(|i* - i|), currents normalised by i_lim;
    over the last axis."""
    (ref_d, ref_q), (i_d, i_q) = components(i_ref_dq), components(i_dq)
    return -(1.0 - gamma) / 2.0 * (np.sqrt(abs(ref_d - i_d)) + np.sqrt(abs(ref_q - i_q)))


# --- references --------------------------------------------------------------------------------

def check_references(references: np.ndarray) -> np.ndarray:
    """An (n, 2) array of normalised [i*_sd, i*_sq] in [-1, 1] (the current limit), n >= 1."""
    refs = np.asarray(references, dtype=float)
    if refs.ndim != 2 or refs.shape[0] < 1 or refs.shape[1] != 2:
        raise InputError(f"drive references must have shape (n, 2) with n >= 1 ([i_sd, i_sq] rows), got {refs.shape}")
    bad = ~np.isfinite(refs) | (np.abs(refs) > 1.0)
    if bad.any():
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        raise InputError(f"drive reference {row} = {refs[row].tolist()}: normalised currents must lie in [-1, 1]")
    return refs


def draw_training_reference(rng: np.random.Generator) -> np.ndarray:
    """One episode's reference table (1, 2): i*_sd ~ U(-1, 0), i*_sq ~ U(-1, 1), normalised."""
    return np.array([[rng.uniform(-1.0, 0.0), rng.uniform(-1.0, 1.0)]])


def gem_reference_rng(seed: int) -> np.random.Generator:
    """The generator GEM's reference generator draws from in the episode GEM's `reset(seed=seed)` starts.

    GEM spawns one seed sequence per component from SeedSequence(seed) (physical system, reference
    generator, reward, constraint monitor: the reference generator is child 1); the generator then
    takes its own first child at seeding and its second at the episode's reset.
    """
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1, 1)))


def reference_at(table: np.ndarray, block_steps: int, step: int) -> np.ndarray:
    """The reference active during step `step` (0-based): row step // block_steps, the last row held."""
    return table[min(step // block_steps, len(table) - 1)]


# --- the state holder --------------------------------------------------------------------------

class DriveStep(NamedTuple):
    """What one plant step gives, batch shape leading: currents and references normalised by i_lim."""

    i_dq: np.ndarray           # (..., 2) currents at the end of the step / i_lim
    i_ref_dq: np.ndarray       # (..., 2) the reference this step is scored against / i_lim
    next_i_ref_dq: np.ndarray  # (..., 2) the reference the next step is scored against / i_lim
    u_dq_v: np.ndarray         # (..., 2) dq voltage applied during the step [V]
    reward_task: np.ndarray    # (...,) current_tracking_reward with gamma = 0


class DrivePlant:
    """The drive as GEM simulates it (module docstring), exactly, for envs of shape `batch_shape`.

    State (plain numpy data, so a checkpoint captures it): the currents `i_dq` [A], the abc action
    waiting out the dead time `pending_m_abc`, the step count `steps` (shared by the batch, whose
    episodes start together) and the episode's reference table `references`, (n, *batch_shape, 2)
    normalised. The discretisation is rebuilt from the parameters.
    """

    def __init__(self, params: DriveParams = DriveParams(), block_steps: int = 500,
                 batch_shape: tuple[int, ...] = ()):
        if isinstance(block_steps, bool) or not isinstance(block_steps, (int, np.integer)) or block_steps < 1:
            raise InputError(f"block_steps must be an integer >= 1, got {block_steps!r}")
        self.params = params
        self.block_steps = int(block_steps)
        self.batch_shape = tuple(batch_shape)
        self.zoh = zoh_discretise(params)
        self._omega_ts = params.omega_el * params.ts_s       # electrical angle per step [rad]
        self.reset(np.zeros((1,) + self.batch_shape + (2,)))

    def reset(self, references: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Zero currents, no pending action, step 0, the episode's `references` (n, *batch_shape, 2).
        Returns the normalised currents and the first reference (what GEM's reset observes)."""
        references = np.asarray(references, dtype=float)
        if references.ndim < 2 or references.shape[1:] != self.batch_shape + (2,):
            raise InputError(f"DrivePlant references must have shape (n, *{self.batch_shape + (2,)}), "
                             f"got {references.shape}")
        self.references = references
        self.i_dq = np.zeros(self.batch_shape + (2,))
        self.pending_m_abc = np.zeros(self.batch_shape + (3,))
        self.steps = 0
        return self.i_dq / self.params.i_lim, reference_at(references, self.block_steps, 0)

    def step(self, action_dq: np.ndarray) -> DriveStep:
        """Apply the normalised dq action `action_dq` (..., 2), already in [-1, 1], as GEM would."""
        p = self.params
        theta = self.steps * self._omega_ts                  # electrical angle at the start of the step
        m_abc = dq_to_abc(action_dq, theta + 1.5 * self._omega_ts)
        applied, self.pending_m_abc = self.pending_m_abc, m_abc
        u_dq = abc_to_dq(bridge_phase_voltages(applied, p.u_supply), theta)
        self.i_dq = zoh_step(self.i_dq, u_dq, self.zoh)
        i_ref = reference_at(self.references, self.block_steps, self.steps)
        self.steps += 1
        i_dq = self.i_dq / p.i_lim
        return DriveStep(i_dq, i_ref, reference_at(self.references, self.block_steps, self.steps), u_dq,
                         current_tracking_reward(i_ref, i_dq, 0.0))
