"""Grid env conventions, SEC and feature wrappers, PI baseline."""
import math

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

from envs.agent_env import make_agent_env
from envs.errors import InputError
from envs.grid.env import GridEnv
from envs.grid.frames import abc_to_dq0, dq0_to_abc
from envs.grid.load import ConstantLoad
from envs.grid.pi import GridCascadePI
from envs.grid.plant import GridParams
from envs.registry import get_test_case
from envs.wrappers import SecWrapper, penalty_scale

P = GridParams()


def quiet_env(**kwargs):
    return GridEnv(load=ConstantLoad(50.0), random_initial_state=False, noise=False, **kwargs)


def test_dead_time_delays_every_action_by_one_step():
    env = quiet_env()
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, 0.0, 0.0]))
    assert np.all(info["m_abc"] == 0.0) and np.all(info["v_dq0"] == 0.0)
    _, _, _, _, info = env.step(np.zeros(3))
    # the first action, transformed with the reset angle 0, is applied during the second step
    np.testing.assert_allclose(info["m_abc"], dq0_to_abc(np.array([0.5, 0.0, 0.0]), 0.0))
    assert np.abs(info["v_dq0"]).max() > 1.0


@pytest.mark.parametrize("u", [[1.5, 0.0, 0.0], [0.3, -0.2, 0.1], [0.9, 0.9, 0.0], [-1.2, 0.4, 0.3]])
def test_the_plant_clips_the_action_only_per_phase_in_abc(u):
    """The authors' plant clips in abc only: a dq0 action outside the unit box whose abc image is
    inside reaches the plant unchanged (SEC's anti-windup assumes this limit, `saturate`)."""
    env = quiet_env()
    env.reset(seed=0)
    for _ in range(7):                                   # some angle other than 0
        env.step(np.zeros(3))
    theta = env.theta_rad
    expected = np.clip(dq0_to_abc(np.array(u), theta), -1.0, 1.0)
    np.testing.assert_allclose(env.saturate(np.array(u)), abc_to_dq0(expected, theta), atol=1e-12)
    env.step(np.array(u))
    _, _, _, _, info = env.step(np.zeros(3))             # dead time: applied one step later
    np.testing.assert_allclose(info["m_abc"], expected, atol=1e-12)


def test_a_d_action_of_1_5_reaches_the_plant_as_the_abc_clip():
    env = quiet_env()
    env.reset(seed=0)
    env.step(np.array([1.5, 0.0, 0.0]))                  # angle 0: abc = [1.5, -0.75, -0.75]
    _, _, _, _, info = env.step(np.zeros(3))
    np.testing.assert_allclose(info["m_abc"], [1.0, -0.75, -0.75], atol=1e-12)


def test_observation_uses_angle_of_steps_done_and_rewards_match_formula():
    env = quiet_env(reward_gamma=0.9)
    env.reset(seed=0)
    for k in range(1, 6):
        obs, reward, _, _, info = env.step(np.array([0.8, 0.1, 0.0]))
        theta = 2 * math.pi * 60 * k * 1e-4
        np.testing.assert_allclose(obs[3:6] * P.v_lim, abc_to_dq0(env.plant.v_abc, theta), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(obs[0:3] * P.i_lim, abc_to_dq0(env.plant.i_abc, theta), rtol=1e-5, atol=1e-5)
        error = np.array([P.v_nom, 0, 0]) - info["v_dq0"]
        expected = -1 / 3 * sum(math.sqrt(abs(e) / 285.0) for e in error)
        assert info["reward_task"] == pytest.approx(expected)
        assert reward == pytest.approx((1 - 0.9) * expected)
    np.testing.assert_allclose(obs[6:9], np.array([P.v_nom, 0, 0]) / P.v_lim, rtol=1e-6)


@pytest.mark.slow
def test_noise_is_seeded_with_the_specified_standard_deviation():
    def run(seed):
        env = GridEnv(load=ConstantLoad(50.0), random_initial_state=False, episode_steps=4000)
        env.reset(seed=seed)
        diffs = []
        for _ in range(4000):
            _, _, _, _, info = env.step(np.zeros(3))
            diffs.append(dq0_to_abc(info["v_measured_dq0"] - info["v_dq0"], env.theta_rad))
        return np.array(diffs)

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.std() == pytest.approx(0.4, rel=0.03)


def test_truncation_and_random_initial_state():
    env = GridEnv(episode_steps=3)
    obs, _ = env.reset(seed=4)
    assert np.abs(obs[:6]).max() > 0.01  # random initial state
    flags = [env.step(np.zeros(3))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


@pytest.mark.parametrize("action, message", [
    (np.zeros(2), "shape"), (np.array([0.0, np.nan, 0.0]), "finite"), (np.zeros((3, 1)), "shape"),
])
def test_env_rejects_bad_actions(action, message, sec_config):
    env = GridEnv()
    env.reset(seed=0)
    with pytest.raises(InputError, match=message):
        env.step(action)
    sec = make_agent_env("grid", episode_steps=10, past_measurements=2, sec=sec_config(), reward_gamma=0.9)
    sec.reset(seed=0)
    with pytest.raises(InputError):
        sec.step(np.full(6, np.nan) if message == "finite" else np.zeros(4))


class LinearPlant(gym.Env):
    """A 2-output test plant: y = u (applied action), reference 0.5; records what it was given."""

    n_tracked = 2

    def __init__(self):
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(4,), dtype=np.float32)
        self.applied = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.array([0, 0, 0.5, 0.5], np.float32), {}

    def step(self, action):
        self.applied.append(np.array(action))
        obs = np.array([*action, 0.5, 0.5], np.float32)
        return obs, -1.0, False, False, {"reward_task": -1.0, "reward_noise_free": -1.0}


def test_sec_integrator_and_anti_windup_by_hand(sec_config):
    config = sec_config(integrator_gain=0.5, anti_windup_gain=0.25, penalty_p=0.0, penalty_i=0.0)
    env = SecWrapper(LinearPlant(), config)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.1, -0.2, 0.4, 0.2]))
    # zeta = 0.5 * [0.4, 0.2]; u = u_P + zeta = [0.3, -0.1]: inside the box, no anti-windup
    np.testing.assert_allclose(env.zeta, [0.2, 0.1])
    np.testing.assert_allclose(env.env.applied[-1], [0.3, -0.1])
    np.testing.assert_allclose(info["action_memory"], [0.1, -0.2, 0.2, 0.1])
    env.step(np.array([0.9, 0.0, 1.0, 0.0]))
    # zeta = [0.7, 0.1]; u = [1.6, 0.1] -> clip [1.0, 0.1]; zeta_1 += 0.25 * (1.0 - 1.6)
    np.testing.assert_allclose(env.env.applied[-1], [1.0, 0.1])
    np.testing.assert_allclose(env.zeta, [0.7 - 0.15, 0.1])
    env.reset(seed=1)
    np.testing.assert_array_equal(env.zeta, [0.0, 0.0])


def test_sec_anti_windup_uses_the_abc_clip_on_the_grid(sec_config):
    config = sec_config(integrator_gain=1.0, anti_windup_gain=0.5)
    env = SecWrapper(quiet_env(), config)
    env.reset(seed=0)
    env.step(np.array([0.0, 0.0, 0.0, 0.5, 0.0, 0.0]))   # zeta_d = 0.5; abc max 0.5: no clip
    np.testing.assert_allclose(env.zeta, [0.5, 0, 0], atol=1e-12)
    action = np.array([0.5, 0.6, 0.0, 0.0, 0.0, 0.0])
    theta = env.unwrapped.theta_rad
    u = np.array([1.0, 0.6, 0.0])                        # |u_dq| = 1.17: some phase exceeds 1
    clipped = abc_to_dq0(np.clip(dq0_to_abc(u, theta), -1, 1), theta)
    assert np.abs(dq0_to_abc(u, theta)).max() > 1.0
    env.step(action)
    np.testing.assert_allclose(env.zeta, np.array([0.5, 0, 0]) + 0.5 * (clipped - u), atol=1e-12)


def test_penalty_schedule_and_combined_reward(sec_config):
    assert penalty_scale(1.5, 0.2, 1000, 0) == 1.5
    assert penalty_scale(1.5, 0.2, 1000, 200) == 1.5
    assert penalty_scale(1.5, 0.2, 1000, 600) == pytest.approx(0.75)
    assert penalty_scale(1.5, 0.2, 1000, 1000) == 0.0
    assert penalty_scale(1.5, 0.2, 1000, 5000) == 0.0
    assert penalty_scale(1.5, 0.2, 0, 10) == 0.0          # no schedule outside training
    config = sec_config(penalty_p=1.0, penalty_i=2.0, penalty_p_decay_start=0.5, penalty_i_decay_start=0.0,
                        gamma=0.9, total_steps=100)
    env = SecWrapper(LinearPlant(), config)
    env.reset(seed=0)
    env.set_training_step(75)
    _, reward, _, _, info = env.step(np.array([0.25, 0.04, 0.09, 0.16]))
    kappa_p, kappa_i = 0.5, 0.5                          # half-way down both ramps
    r_p = -kappa_p * 0.1 / 2 * (0.5 + 0.2)
    r_i = -kappa_i * 0.1 / 2 * (0.3 + 0.4)
    assert info["penalty_p"] == pytest.approx(r_p) and info["penalty_i"] == pytest.approx(r_i)
    assert reward == pytest.approx((-1.0 + r_p + r_i) / (1 + kappa_p + kappa_i))
    assert info["reward_task"] == -1.0
    assert env.training_step == 76


def test_feature_layout_sec_and_plain(sec_config):
    sec = make_agent_env("grid", episode_steps=50, past_measurements=5, sec=sec_config(), reward_gamma=0.9)
    plain = make_agent_env("grid", episode_steps=50, past_measurements=5, sec=None, reward_gamma=0.9)
    assert sec.observation_space.shape == (33,) and sec.action_space.shape == (6,)
    assert plain.observation_space.shape == (30,) and plain.action_space.shape == (3,)
    obs, _ = sec.reset(seed=3)
    np.testing.assert_array_equal(obs[12:], 0.0)                  # u_P, zeta and the past start at zero
    np.testing.assert_allclose(obs[9:12], (obs[6:9] - obs[3:6]) / 2, rtol=1e-6)
    v_history = [obs[3:6]]
    action = np.array([0.1, 0.2, 0.0, 0.3, -0.3, 0.1], np.float32)
    for _ in range(3):
        obs, _, _, _, _ = sec.step(action)
        v_history.append(obs[3:6])
    zeta = sec.env.zeta
    np.testing.assert_allclose(obs[12:15], action[:3])
    np.testing.assert_allclose(obs[15:18], zeta, rtol=1e-6)
    np.testing.assert_allclose(obs[18:21], v_history[-2])         # v at k-1
    np.testing.assert_allclose(obs[21:24], v_history[-3])         # v at k-2
    np.testing.assert_allclose(obs[27:33], 0.0)                   # k-4, k-5 not yet seen
    plain.reset(seed=3)
    obs, _, _, _, _ = plain.step(np.array([0.4, -2.0, 0.0]))
    np.testing.assert_allclose(obs[12:15], [0.4, -1.0, 0.0])     # previous (clipped) action


@pytest.mark.parametrize("sec", [True, False])
def test_agent_envs_pass_sb3_env_checker(sec, sec_config):
    env = make_agent_env("grid", episode_steps=100, past_measurements=5,
                         sec=sec_config(total_steps=1000) if sec else None, reward_gamma=0.95)
    check_env(env, warn=False)


@pytest.mark.slow
def test_pi_lands_on_the_papers_steady_state_number():
    result = get_test_case("grid", "steady-state").run(GridCascadePI())
    assert result.mean_reward == pytest.approx(-0.0276, abs=0.0005)
    # noise alone costs about -0.0264 (docs/evaluation.md); the PI's true control error is smaller
    assert result.mean_reward < result.mean_reward_noise_free < -0.005


@pytest.mark.slow
def test_pi_frame_convention_matters():
    """One step of angle offset must hurt (docs/benchmarks.md, grid baseline): the test case is sensitive to
    the frame."""
    delta = 2 * math.pi * 60 * 1e-4
    rotation = np.array([[math.cos(delta), math.sin(delta), 0], [-math.sin(delta), math.cos(delta), 0], [0, 0, 1]])

    class LaggingPI(GridCascadePI):
        """Sees the measurements in the frame of the previous step."""

        def __call__(self, obs):
            lagged = obs.copy()
            lagged[0:3], lagged[3:6] = rotation.T @ obs[0:3], rotation.T @ obs[3:6]
            return super().__call__(lagged)

    good = get_test_case("grid", "steady-state").run(GridCascadePI())
    bad = get_test_case("grid", "steady-state").run(LaggingPI())
    assert bad.mean_reward_noise_free < good.mean_reward_noise_free - 0.001


def test_controllers_see_identical_noise_and_loads():
    case = get_test_case("grid", "hpo", episodes=2, episode_steps=300)
    a = case.run(GridCascadePI(), trace=True).trace
    b = case.run(lambda obs: np.zeros(3), trace=True).trace
    np.testing.assert_array_equal(a["r_load_ohm"], b["r_load_ohm"])
    noise_a = a[["v_measured_d", "v_measured_q"]].to_numpy() - a[["v_d", "v_q"]].to_numpy()
    assert len(a) == 600 and np.abs(noise_a).max() > 0


def test_test_case_runs_a_plain_sb3_model():
    from stable_baselines3 import DDPG

    case = get_test_case("grid", "hpo", episodes=1, episode_steps=50)
    model = DDPG("MlpPolicy", case.make_env(), policy_kwargs={"net_arch": [8]}, seed=0)
    first, second = case.run(model), case.run(model)
    assert first.mean_reward == second.mean_reward < 0
