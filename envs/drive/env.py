"""Drive benchmark: PMSM current control on gym-electric-motor (GEM) (SPEC section 3).

GEM simulates the plant (supply, B6 converter, PMSM, constant-speed load); this module only
configures it and adds the two GEM components the benchmark defines: the current references
(`CurrentReferenceGenerator`) and the task reward (`CurrentTrackingReward`). `DriveEnv` turns
GEM's tuple observation into the flat vector the feature and SEC wrappers expect.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import gym_electric_motor as gem
import gymnasium as gym
import numpy as np
from gym_electric_motor.physical_system_wrappers import DeadTimeProcessor, DqToAbcActionProcessor
from gym_electric_motor.physical_systems import (ConstantSpeedLoad, ContB6BridgeConverter, EulerSolver,
                                                 IdealVoltageSupply, PermanentMagnetSynchronousMotor,
                                                 ScipyOdeSolver)
from gym_electric_motor.random_component import RandomComponent

from envs.errors import InputError
from envs.plant import check_action, clip_unit

Solver = Literal["dopri5", "euler"]
# dopri5 (GEM's scipy default) by measurement on the 10 000-step PI test: within 2e-9 A of a
# tightly integrated run, where forward Euler at ts is off by up to 3.4 A in transients; Euler is
# only ~1.4x faster, which is nothing next to an agent's update cost (SPEC section 8).
SOLVERS: tuple[str, ...] = get_args(Solver)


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


def current_tracking_reward(i_ref_dq: np.ndarray, i_dq: np.ndarray, gamma: float) -> float:
    """Mean root error r_i = -(1 - gamma)/2 sum_{d,q} sqrt(|i* - i|), currents normalised by i_lim."""
    return float(-(1.0 - gamma) / 2.0 * np.sqrt(np.abs(i_ref_dq - i_dq)).sum())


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


class CurrentReferenceGenerator(gem.ReferenceGenerator, RandomComponent):
    """GEM reference generator for [i_sd, i_sq], normalised by i_lim, piecewise constant.

    With `references=None` it draws one reference per episode at reset, i*_sd ~ U(-1, 0),
    i*_sq ~ U(-1, 1), from GEM's per-episode random generator (so GEM's seeding covers it).
    Otherwise it plays the (n, 2) schedule, each row for `block_steps` steps, holding the last.

    GEM asks for the reference twice per step, after simulating it: `get_reference` is what the
    step just simulated is scored against, `get_reference_observation` the one the coming step
    will be scored against (what the controller must see). Both follow from the step count k of
    the physical system, so reference j is active during steps [j, j + 1) * block_steps.
    """

    def __init__(self, references: np.ndarray | None = None, block_steps: int = 500):
        gem.ReferenceGenerator.__init__(self)
        RandomComponent.__init__(self)
        if block_steps < 1:
            raise InputError(f"block_steps must be >= 1, got {block_steps}")
        self.schedule = None if references is None else check_references(references)
        self.block_steps = int(block_steps)
        self._table = np.zeros((1, 2))
        self._reference_names = ["i_sd", "i_sq"]
        self.reference_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)

    def set_modules(self, physical_system) -> None:
        super().set_modules(physical_system)
        names = list(physical_system.state_names)
        self._indices = [names.index("i_sd"), names.index("i_sq")]
        self._referenced_states = np.isin(names, self._reference_names)
        self._n_states = len(names)

    def reset(self, initial_state=None, initial_reference=None):
        self.next_generator()
        if self.schedule is None:
            rng = self.random_generator
            self._table = np.array([[rng.uniform(-1.0, 0.0), rng.uniform(-1.0, 1.0)]])
        else:
            self._table = self.schedule
        return super().reset(initial_state)

    def reference_at(self, step: int) -> np.ndarray:
        """[i*_sd, i*_sq] / i_lim active during step `step` (0-based)."""
        return self._table[min(step // self.block_steps, len(self._table) - 1)]

    def get_reference(self, *_, **__) -> np.ndarray:
        reference = np.zeros(self._n_states)
        reference[self._indices] = self.reference_at(max(self._physical_system.k - 1, 0))
        return reference

    def get_reference_observation(self, *_, **__) -> np.ndarray:
        return self.reference_at(self._physical_system.k).copy()


class CurrentTrackingReward(gem.RewardFunction):
    """`current_tracking_reward` with gamma = 0 on GEM's normalised state (the evaluation metric)."""

    def set_modules(self, physical_system, reference_generator, constraint_monitor) -> None:
        names = list(physical_system.state_names)
        self._indices = [names.index("i_sd"), names.index("i_sq")]

    def reward(self, state, reference, k=None, action=None, violation_degree=0.0) -> float:
        return current_tracking_reward(reference[self._indices], state[self._indices], 0.0)


def make_gem_env(references: CurrentReferenceGenerator, solver: Solver = "dopri5",
                 params: DriveParams = DriveParams()) -> gem.core.ElectricMotorEnvironment:
    """GEM's continuous PMSM current-control env with the paper's motor, dq-voltage actions.

    Dead time: the action of step k is applied during step k + 1 (GEM's wrapper, which also
    advances the dq-to-abc angle by the extra step). No constraints, so no termination at the
    current limit; no dashboard.
    """
    if solver not in SOLVERS:
        raise InputError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    p = params
    limits = dict(i=p.i_lim, omega=p.omega_lim, u=p.u_lim)
    motor = PermanentMagnetSynchronousMotor(
        motor_parameter=dict(r_s=p.r_s_ohm, l_d=p.l_d_h, l_q=p.l_q_h, psi_p=p.psi_p_wb, p=p.pole_pairs,
                             j_rotor=p.j_rotor_kg_m2),
        limit_values=limits,
        nominal_values={name: p.nominal_fraction * value for name, value in limits.items()},
    )
    env = gem.make(
        "Cont-CC-PMSM-v0",
        supply=IdealVoltageSupply(u_nominal=p.u_supply),
        converter=ContB6BridgeConverter(tau=p.ts_s),
        motor=motor,
        load=ConstantSpeedLoad(omega_fixed=p.omega_mech),
        ode_solver=EulerSolver() if solver == "euler" else ScipyOdeSolver("dopri5"),
        reference_generator=references,
        reward_function=CurrentTrackingReward(),
        visualization=(),
        constraints=(),
        physical_system_wrappers=(DeadTimeProcessor(steps=1), DqToAbcActionProcessor.make("PMSM")),
        tau=p.ts_s,
        disable_env_checker=True,
    )
    # gymnasium's wrappers only check what DriveEnv already checks; skip their per-step cost
    return env.unwrapped


class DriveEnv(gym.Env):
    """PMSM current control in the rotor-fixed dq frame, normalised.

    Observation (`observation_dtype`, float32 by default): [i_dq / i_lim (2), i*_dq / i_lim (2)];
    i* is the reference the next step is scored against. Action: dq voltage in [-1, 1]^2
    (1 = u_supply / 2), clipped to the box, applied one step later (dead time; zeros first;
    GEM's converter further clips each phase to +-u_supply / 2). Reward: `current_tracking_reward` with
    discount `reward_gamma`; no measurement noise, so `info["reward_noise_free"]` equals
    `info["reward_task"]`. `info["tracking_error"]` is i*_dq - i_dq [A]. Episodes end by
    truncation after `episode_steps`.

    References: `random_references=True` draws one per episode at reset (training); otherwise
    `references` ((n, 2), normalised) are played in one episode, each for `block_steps` steps.
    `reset(seed=s)` reproduces the episode; one seed at the first reset makes a whole run
    reproducible, since later resets draw GEM's seed from this env's generator.
    """

    metadata = {"render_modes": []}
    n_tracked = 2
    has_measurement_noise = False

    def __init__(self, episode_steps: int = 1000, reward_gamma: float = 0.0, random_references: bool = True,
                 references: np.ndarray | None = None, block_steps: int = 500, solver: Solver = "dopri5",
                 observation_dtype: type[np.floating] = np.float32, params: DriveParams = DriveParams()):
        if episode_steps < 1:
            raise InputError(f"episode_steps must be >= 1, got {episode_steps}")
        if random_references == (references is not None):
            raise InputError("DriveEnv needs either random_references=True or a reference schedule "
                             "(references=(n, 2) array), not both or neither")
        self.params = params
        self.ts_s = params.ts_s
        self.episode_steps = int(episode_steps)
        self.reward_gamma = reward_gamma
        self.references = CurrentReferenceGenerator(references, block_steps)
        self.gem_env = make_gem_env(self.references, solver, params)
        names = list(self.gem_env.physical_system.state_names)
        self._i_idx = [names.index("i_sd"), names.index("i_sq")]
        self._u_idx = [names.index("u_sd"), names.index("u_sq")]
        self._limits = self.gem_env.physical_system.limits
        self.observation_dtype = observation_dtype
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=observation_dtype)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.steps = 0
        # GEM reseeds itself from OS entropy on every unseeded reset; a seed from our stream keeps runs reproducible
        (state, reference), _ = self.gem_env.reset(seed=int(self.np_random.integers(0, 2**63)))
        i_dq = state[self._i_idx]
        obs = np.concatenate([i_dq, reference]).astype(self.observation_dtype)
        return obs, {"i_dq": i_dq * self.params.i_lim, "i_ref_dq": reference * self.params.i_lim}

    def step(self, action: np.ndarray):
        action = clip_unit(check_action(action, self.action_space, "DriveEnv"))
        (state, next_reference), reward_task, _, _, _ = self.gem_env.step(action)
        i_lim = self.params.i_lim
        i_dq = state[self._i_idx]
        i_ref_dq = self.references.reference_at(self.steps) * i_lim  # the reference this step is scored against
        info = {
            "i_dq": i_dq * i_lim,
            "i_ref_dq": i_ref_dq,
            "u_dq": state[self._u_idx] * self._limits[self._u_idx],        # applied (dead-time delayed) voltage [V]
            "reward_task": reward_task,
            "reward_noise_free": reward_task,  # no measurement noise on the drive: kept for the plant contract
            "tracking_error": i_ref_dq - i_dq * i_lim,
        }
        self.steps += 1
        obs = np.concatenate([i_dq, next_reference]).astype(self.observation_dtype)
        return obs, reward_task * (1.0 - self.reward_gamma), False, self.steps >= self.episode_steps, info
