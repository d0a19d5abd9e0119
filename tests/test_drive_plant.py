"""The exact drive plant (envs.drive.plant) against independent math (scipy), against
gym-electric-motor (GEM, the reference simulator), batched against single envs, and a drive training
run killed and resumed.

Tolerances against GEM, and why (measured on the 20-reference test episode, 10 000 steps, for the
PI, seeded random actions and a PI led beyond the current limit):
- currents: 1e-6 A. GEM integrates with scipy's dopri5 at its default rtol 1e-6, atol 1e-12;
  measured against the exact plant: 2.3e-9 A (PI), 7e-8 A (random actions, currents up to 1450 A).
  A tight integration of the same voltages agrees with the exact plant to 2e-11 A and with GEM to
  7e-8 A: the difference is GEM's integration error. With GEM's tolerances tightened to 1e-13,
  1.3e-9 A remain (PI): GEM integrates the rotor angle as an ODE state and accumulates time in
  floats, so its angle drifts (-7e-11 rad after 10 000 steps) and turns the applied voltage by that.
- applied voltage: 1e-7 V (measured 5e-9 V, that angle drift).
- observations (currents / i_lim): 1e-9 (measured <= 3.2e-10).
- rewards: r = -1/2 sum sqrt(|e| / i_lim) has an unbounded slope at zero error, so where the PI
  settles (|e| ~ 1e-9 A) GEM's ~1e-9 A error moves the reward by up to 2e-8 (random: 5e-9, beyond
  the limit: 5e-10). Not 1e-9 then; the test holds the rewards to what the currents imply,
  |sqrt(a) - sqrt(b)| <= sqrt(|a - b|), and to 1e-7.
- the PI's test-case metrics: 1e-9 (measured <= 7e-10), except the steady-state metric (-4.55e-6):
  it averages exactly those square roots of ~1e-9 A errors, measured 1.1e-9 apart with GEM's
  default and with its tightened solver alike; 2e-9 there.
"""
import warnings

import numpy as np
import pandas as pd
import pytest
import torch
from gym_electric_motor.physical_systems import ContB6BridgeConverter
from gym_electric_motor.physical_systems.electric_motors import ThreePhaseMotor
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from envs.drive.cases import stored_references
from envs.drive.env import DriveEnv
from envs.drive.pi import DrivePI
from envs.drive.plant import (
    DriveParams,
    DrivePlant,
    abc_to_dq,
    bridge_phase_voltages,
    dq_system,
    dq_to_abc,
    zoh_discretise,
)
from envs.drive.vector import VectorDriveEnv
from envs.errors import InputError
from envs.registry import get_test_case
from hpo.agents import schema
from hpo.agents.evaluation import evaluate_model
from hpo.agents.training import train

pytestmark = pytest.mark.slow

P = DriveParams()
W_TS = P.omega_el * P.ts_s


# --- the plant against independent math -------------------------------------------------------

@pytest.mark.parametrize("params", [P, DriveParams(speed_rpm=0.0), DriveParams(speed_rpm=0.0, l_q_h=0.37e-3)],
                         ids=["1000rpm", "standstill", "standstill-equal-inductances"])
def test_zero_order_hold_equals_scipy_expm_of_the_augmented_system(params):
    """Rotating (complex eigenvalues), real and repeated eigenvalues: the three cases of the closed form."""
    a, b, _ = dq_system(params)
    augmented = np.zeros((4, 4))
    augmented[:2, :2], augmented[:2, 2:] = a, b
    reference = expm(augmented * params.ts_s)          # [[Phi, Gamma], [0, I]]
    zoh = zoh_discretise(params)
    np.testing.assert_allclose(zoh.phi, reference[:2, :2], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(zoh.gamma, reference[:2, 2:], rtol=1e-12, atol=1e-15)


def test_plant_trajectory_equals_a_tight_integration_of_the_continuous_equations():
    """The continuous dq equations written out here (not the plant's A, B), integrated by DOP853 at
    rtol 1e-12 with the voltage the plant applied; the actions saturate the bridge often."""
    plant = DrivePlant(P)
    plant.reset(np.zeros((1, 2)))
    actions = np.random.default_rng(4).uniform(-1.0, 1.0, (400, 2))
    i_ref, previous = np.zeros(2), np.zeros(2)
    w, max_gap, saturated = P.omega_el, 0.0, 0

    def currents(_, i, u):
        return [(u[0] - P.r_s_ohm * i[0] + w * P.l_q_h * i[1]) / P.l_d_h,
                (u[1] - P.r_s_ohm * i[1] - w * P.l_d_h * i[0] - w * P.psi_p_wb) / P.l_q_h]

    for action in actions:
        out = plant.step(action)
        i_ref = solve_ivp(currents, (0.0, P.ts_s), i_ref, args=(out.u_dq_v,), method="DOP853", rtol=1e-12,
                          atol=1e-12).y[:, -1]
        max_gap = max(max_gap, np.abs(out.i_dq * P.i_lim - i_ref).max())
        # unsaturated, the applied voltage is the last action turned by half a step (GEM's advance)
        c, s = np.cos(0.5 * W_TS), np.sin(0.5 * W_TS)
        unsaturated = P.u_action * np.array([c * previous[0] - s * previous[1], s * previous[0] + c * previous[1]])
        # a dq vector of length |a| puts at most |a| and at least |a| sqrt(3)/2 on some phase
        if np.hypot(*previous) <= 1.0:
            np.testing.assert_allclose(out.u_dq_v, unsaturated, rtol=0, atol=1e-10)
        saturated += np.hypot(*previous) > 2.0 / np.sqrt(3.0)
        previous = action
    assert max_gap < 1e-8 and saturated > 20         # measured 4e-12 A; 27 of 400 steps saturate


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_frames_and_bridge_are_gems(shape):
    rng = np.random.default_rng(1)
    x_dq, x_abc, theta = rng.normal(size=shape + (2,)), rng.normal(size=shape + (3,)), 2.7
    ours_abc, ours_dq = dq_to_abc(x_dq, theta), abc_to_dq(x_abc, theta)
    assert ours_abc.shape == shape + (3,) and ours_dq.shape == shape + (2,)
    for index in np.ndindex(shape):
        gem_abc = ThreePhaseMotor.t_32(ThreePhaseMotor.q(x_dq[index], theta))
        gem_dq = ThreePhaseMotor.q_inv(ThreePhaseMotor.t_23(x_abc[index]), theta)
        np.testing.assert_allclose(ours_abc[index], gem_abc, rtol=0, atol=1e-14)
        np.testing.assert_allclose(ours_dq[index], gem_dq, rtol=0, atol=1e-14)
    np.testing.assert_allclose(abc_to_dq(dq_to_abc(x_dq, theta), theta), x_dq, atol=1e-14)
    converter = ContB6BridgeConverter(tau=P.ts_s)
    converter.reset()
    m_abc = np.array([0.3, -1.7, 1.2])
    converter.set_action(m_abc, 0.0)
    gem_v = np.array(converter.convert(np.zeros(3), 0.0)) * P.u_supply
    np.testing.assert_allclose(bridge_phase_voltages(m_abc, P.u_supply), gem_v, atol=1e-12)   # [60, -200, 200] V


def test_bad_drive_parameters_are_refused():
    with pytest.raises(InputError, match=r"DriveParams.r_s_ohm = 0.0 must be finite and > 0"):
        DriveParams(r_s_ohm=0.0)
    for plant in ("gem", "vector"):
        with pytest.raises(InputError, match="block_steps must be an integer >= 1, got 0"):
            DriveEnv(random_references=False, references=[[-0.1, 0.2]], block_steps=0, plant=plant)
    with pytest.raises(InputError, match=r"references must have shape \(n, \*\(4, 2\)\), got \(3, 2\)"):
        DrivePlant(P, batch_shape=(4,)).reset(np.zeros((3, 2)))


# --- the plant against GEM --------------------------------------------------------------------

class OverCurrent:
    """The PI led to [-0.2, 1.2] i_lim (beyond the limit) and [-0.2, 0.5] i_lim in turn, 100 steps each."""

    def __init__(self):
        self.pi = DrivePI()

    def __call__(self, obs, step):
        target = [-0.2, 1.2 if (step // 100) % 2 else 0.5]
        return self.pi(np.concatenate([obs[:2], target]))


def pi_policy():
    pi = DrivePI()
    return lambda obs, _step: pi(obs)


def random_policy():
    actions = np.random.default_rng(11).uniform(-1.0, 1.0, (20 * 500, 2))
    return lambda _obs, step: actions[step]


POLICIES = {"pi": pi_policy, "random": random_policy, "overcurrent": OverCurrent}


def run_references_episode(plant: str, policy) -> dict[str, np.ndarray]:
    env = get_test_case("drive", "references", plant=plant).make_env()
    obs, _ = env.reset(seed=0)
    rows = {"obs": [obs], "reward": [], "i_dq": [], "u_dq": [], "ended": []}
    for step in range(env.episode_steps):
        obs, reward, terminated, truncated, info = env.step(policy(obs, step))
        for key, value in (("obs", obs), ("reward", reward), ("i_dq", info["i_dq"]), ("u_dq", info["u_dq"]),
                           ("ended", terminated or truncated)):
            rows[key].append(value)
    return {key: np.array(value) for key, value in rows.items()}


@pytest.fixture(scope="module")
def episodes():
    return {name: {plant: run_references_episode(plant, make()) for plant in ("gem", "vector")}
            for name, make in POLICIES.items()}


@pytest.mark.parametrize("policy", list(POLICIES))
def test_vector_plant_equals_gem_over_the_references_test_case(episodes, policy):
    gem, vector = episodes[policy]["gem"], episodes[policy]["vector"]
    assert np.abs(vector["i_dq"] - gem["i_dq"]).max() <= 1e-6
    assert np.abs(vector["u_dq"] - gem["u_dq"]).max() <= 1e-7
    assert np.abs(vector["obs"] - gem["obs"]).max() <= 1e-9
    gap = np.abs(vector["reward"] - gem["reward"])
    # on the normalised currents the rewards see (the observations, float64 here), not on amperes:
    # near zero error one ulp of i / i_lim alone moves the reward by ~1e-8
    sqrt_bound = 0.5 * np.sqrt(np.abs(vector["obs"][1:, :2] - gem["obs"][1:, :2])).sum(axis=1)
    assert (gap <= sqrt_bound + 1e-12).all()                 # the rewards differ as the currents imply
    assert gap.max() < 1e-7                                 # measured 2e-8 (PI), 2e-9 (random)


def test_nothing_happens_at_the_current_limit_on_either_plant_and_at_the_same_steps(episodes):
    for policy in ("random", "overcurrent"):
        beyond = {plant: np.hypot(*run["i_dq"].T) > P.i_lim for plant, run in episodes[policy].items()}
        np.testing.assert_array_equal(beyond["gem"], beyond["vector"])
        assert beyond["vector"].sum() > 100
        for run in episodes[policy].values():
            assert not run["ended"][:-1].any() and run["ended"][-1]       # no termination, truncation at the end
            assert np.abs(run["obs"][:, :2]).max() > 1.3                  # the currents are not clipped either
    crossings = np.flatnonzero(np.diff(beyond["vector"].astype(int)))
    assert len(crossings) > 20


@pytest.mark.parametrize("case, options, tolerance", [
    ("steady-state", {}, 2e-9), ("references", {}, 1e-9), ("reference-changes", {}, 1e-9),
    ("hpo", {"episodes": 4}, 1e-9)])
def test_pi_metrics_equal_on_both_plants(case, options, tolerance):
    gem, vector = (get_test_case("drive", case, plant=plant, **options).run(DrivePI()).summary()
                   for plant in ("gem", "vector"))
    assert gem.keys() == vector.keys()
    for key, value in gem.items():
        if key != "test_case":
            assert vector[key] == pytest.approx(value, abs=tolerance, rel=0), key


def test_both_plants_give_the_same_observation_and_info_layout():
    layouts = []
    for plant in ("gem", "vector"):
        env = DriveEnv(episode_steps=3, plant=plant)
        obs, info = env.reset(seed=2)
        layout = [(obs.dtype, obs.shape), sorted(info)]
        obs, reward, terminated, truncated, info = env.step(np.array([0.3, -0.4], dtype=np.float32))
        layout += [(obs.dtype, obs.shape), type(reward), terminated, truncated,
                   {key: (type(value), np.shape(value)) for key, value in info.items()}]
        layouts.append(layout)
    assert layouts[0] == layouts[1]


def test_both_plants_draw_the_same_training_references():
    gem, vector = DriveEnv(episode_steps=3, plant="gem"), DriveEnv(episode_steps=3, plant="vector")
    first = [np.array_equal(gem.reset(seed=17)[0], vector.reset(seed=17)[0])]
    first += [np.array_equal(gem.reset()[0], vector.reset()[0]) for _ in range(5)]
    assert all(first)


# --- the batch --------------------------------------------------------------------------------

@pytest.mark.parametrize("references", [None, stored_references()[:3]], ids=["random", "schedule"])
def test_vector_drive_env_equals_k_single_envs_bit_for_bit(references):
    seeds, steps = [3, 5, 8, 13], 150

    def make():
        return DriveEnv(episode_steps=steps, reward_gamma=0.9, random_references=references is None,
                        references=references, block_steps=40)

    singles, venv = [make() for _ in seeds], VectorDriveEnv([make() for _ in seeds])
    rng = np.random.default_rng(0)
    for episode in range(2):  # the second reset continues each env's own stream
        reset_seeds = seeds if episode == 0 else [None] * len(seeds)
        expected = np.stack([env.reset(seed=s)[0] for env, s in zip(singles, reset_seeds)])
        np.testing.assert_array_equal(venv.reset(seed=reset_seeds)[0], expected)
        for _ in range(steps):
            actions = rng.uniform(-1.3, 1.3, (len(seeds), 2)).astype(np.float32)   # saturates often
            results = [env.step(a) for env, a in zip(singles, actions)]
            obs, rewards, terminated, truncated, info = venv.step(actions)
            np.testing.assert_array_equal(obs, np.stack([r[0] for r in results]))
            np.testing.assert_array_equal(rewards, [r[1] for r in results])
            for key in ("reward_task", "i_dq", "i_ref_dq", "u_dq", "tracking_error"):
                np.testing.assert_array_equal(info[key], np.stack([r[4][key] for r in results]), err_msg=key)
            assert list(truncated) == [r[3] for r in results] and not terminated.any()


def test_vector_drive_env_refuses_bad_input():
    venv = VectorDriveEnv([DriveEnv(episode_steps=2) for _ in range(2)])
    venv.reset(seed=[0, 1])
    with pytest.raises(InputError, match=r"shape \(2, 2\)"):
        venv.step(np.zeros(2))
    with pytest.raises(InputError, match="env 1 must be finite"):
        venv.step(np.array([[0.0, 0.0], [np.nan, 0.0]]))
    venv.step(np.zeros((2, 2)))
    venv.step(np.zeros((2, 2)))
    with pytest.raises(InputError, match="after the episodes ended"):
        venv.step(np.zeros((2, 2)))
    with pytest.raises(InputError, match="same params"):
        VectorDriveEnv([DriveEnv(episode_steps=5), DriveEnv(episode_steps=6)])
    with pytest.raises(InputError, match=r"DriveEnv\(plant='vector'\) only"):
        VectorDriveEnv([DriveEnv(episode_steps=5, plant="gem")])


# --- exact resume -----------------------------------------------------------------------------

TINY = {"actor_layers": 1, "actor_neurons": 16, "critic_layers": 1, "critic_neurons": 16,
        "episode_steps": 200, "batch_size": 32}


def test_a_killed_drive_run_resumes_exactly(tmp_path):
    """The vector plant's state is plain data: the checkpoint captures the episode in progress."""
    class Killed(Exception):
        pass

    def kill(model, step):
        if step >= 1100:
            raise Killed

    spec = schema.RunSpec("drive", "sec-ddpg", "ddpg", 1500, dict(TINY))
    reference = train(spec, seed=0, out_dir=tmp_path / "whole", checkpoint_every=500, progress=False)
    with pytest.raises(Killed), warnings.catch_warnings():
        # a plant that is not plain data (GEM) checkpoints without the env state, with this warning
        warnings.filterwarnings("error", message="checkpoint without the env state")
        train(spec, seed=0, out_dir=tmp_path / "killed", checkpoint_every=500, eval_callback=kill, eval_every=100,
              progress=False)
    resumed = train(spec, seed=0, out_dir=tmp_path / "killed", checkpoint_every=500, resume=True, progress=False)
    assert resumed.model.get_env().envs[0].unwrapped.plant_name == "vector"
    pd.testing.assert_frame_equal(resumed.curve.drop(columns="wall_s"), reference.curve.drop(columns="wall_s"))
    for a, b in zip(resumed.model.policy.state_dict().values(), reference.model.policy.state_dict().values()):
        assert torch.equal(a, b)
    case = get_test_case("drive", "hpo", episodes=2, episode_steps=300)
    final_scores = [evaluate_model(run.model, spec, case).mean_reward for run in (resumed, reference)]
    assert final_scores[0] == final_scores[1]
