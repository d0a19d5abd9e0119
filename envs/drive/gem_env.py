"""The drive on gym-electric-motor (GEM), the reference simulator of the drive benchmark.

GEM simulates the plant (supply, B6 converter, PMSM, constant-speed load); this module configures
it and adds the two GEM components the benchmark defines: the current references
(`CurrentReferenceGenerator`) and the task reward (`CurrentTrackingReward`). `GemDrive` puts GEM's
env behind the step interface of `envs.drive.plant.DrivePlant`, so `DriveEnv` runs either.
"""
from __future__ import annotations

from typing import Literal, get_args

import gym_electric_motor as gem
import gymnasium as gym
import numpy as np
from gym_electric_motor.physical_system_wrappers import DeadTimeProcessor, DqToAbcActionProcessor
from gym_electric_motor.physical_systems import (
    ConstantSpeedLoad,
    ContB6BridgeConverter,
    EulerSolver,
    IdealVoltageSupply,
    PermanentMagnetSynchronousMotor,
    ScipyOdeSolver,
)
from gym_electric_motor.random_component import RandomComponent

from envs.drive.plant import (
    DriveParams,
    DriveStep,
    check_references,
    current_tracking_reward,
    draw_training_reference,
    reference_at,
)
from envs.errors import InputError

Solver = Literal["dopri5", "euler"]
# dopri5 (GEM's scipy default, rtol 1e-6, atol 1e-12) by measurement on the 10 000-step PI test:
# within 2e-9 A of a tightly integrated run, where forward Euler at ts is off by up to 3.4 A in
# transients; Euler is only ~1.4x faster.
SOLVERS: tuple[str, ...] = get_args(Solver)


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
        if isinstance(block_steps, bool) or not isinstance(block_steps, (int, np.integer)) or block_steps < 1:
            raise InputError(f"block_steps must be an integer >= 1, got {block_steps!r}")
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
        self._table = draw_training_reference(self.random_generator) if self.schedule is None else self.schedule
        return super().reset(initial_state)

    def reference_at(self, step: int) -> np.ndarray:
        """[i*_sd, i*_sq] / i_lim active during step `step` (0-based)."""
        return reference_at(self._table, self.block_steps, step)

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
        return float(current_tracking_reward(reference[self._indices], state[self._indices], 0.0))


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


class GemDrive:
    """GEM's env with `DrivePlant`'s step interface: `reset(seed)` and `step(action) -> DriveStep`."""

    def __init__(self, references: np.ndarray | None, block_steps: int, solver: Solver, params: DriveParams):
        self.references = CurrentReferenceGenerator(references, block_steps)
        self.env = make_gem_env(self.references, solver, params)
        names = list(self.env.physical_system.state_names)
        self._i_idx = [names.index("i_sd"), names.index("i_sq")]
        self._u_idx = [names.index("u_sd"), names.index("u_sq")]
        self._u_limits = self.env.physical_system.limits[self._u_idx]

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """GEM's reset with `seed`: the normalised currents and the first reference."""
        (state, reference), _ = self.env.reset(seed=seed)
        return state[self._i_idx], reference

    def step(self, action_dq: np.ndarray) -> DriveStep:
        step = self.env.physical_system.k
        (state, next_reference), reward_task, _, _, _ = self.env.step(action_dq)
        return DriveStep(state[self._i_idx], self.references.reference_at(step), next_reference,
                         state[self._u_idx] * self._u_limits, np.float64(reward_task))
