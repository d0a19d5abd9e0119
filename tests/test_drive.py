"""Drive benchmark: GEM env configuration, observation/reward layout, references, test cases, PI."""
import json

import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

from envs.agent_env import make_agent_env, wrap_for_agent
from envs.drive.cases import (
    BLOCK_STEPS,
    REFERENCE_CHANGE_WINDOWS,
    draw_references,
    feasible_reference_density,
    stored_references,
)
from envs.drive.env import PLANTS, DriveEnv, DriveParams
from envs.drive.pi import DrivePI
from envs.errors import InputError
from envs.registry import get_test_case
from hpo.cli.main import main

P = DriveParams()
SCHEDULE = np.array([[-0.5, 0.25], [-0.1, -0.75]])


def schedule_env(references=SCHEDULE, block_steps=3, episode_steps=6, **kwargs) -> DriveEnv:
    return DriveEnv(episode_steps=episode_steps, random_references=False, references=references,
                    block_steps=block_steps, **kwargs)


def run_pi(env: DriveEnv, steps: int) -> list[dict]:
    pi = DrivePI()
    obs, _ = env.reset(seed=0)
    infos = []
    for _ in range(steps):
        obs, _, _, _, info = env.step(pi(obs))
        infos.append(info)
    return infos


@pytest.mark.parametrize("plant", PLANTS)
def test_observation_layout_reward_and_reference_timing(plant):
    env = schedule_env(plant=plant)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (4,)
    np.testing.assert_array_equal(obs, np.float32([0.0, 0.0, -0.5, 0.25]))   # zero state, first reference
    for k in range(6):
        obs, reward, terminated, truncated, info = env.step(np.array([0.05, -0.1]))
        i = info["i_dq"] / P.i_lim
        np.testing.assert_allclose(obs[:2], i, rtol=1e-6)
        # step k is scored against the reference active during it; the observation shows the next one
        np.testing.assert_allclose(info["i_ref_dq"] / P.i_lim, SCHEDULE[k // 3])
        np.testing.assert_allclose(obs[2:], SCHEDULE[min((k + 1) // 3, 1)], rtol=1e-6)
        by_hand = -0.5 * (np.sqrt(abs(SCHEDULE[k // 3][0] - i[0])) + np.sqrt(abs(SCHEDULE[k // 3][1] - i[1])))
        assert info["reward_task"] == pytest.approx(by_hand) == reward
        assert info["reward_noise_free"] == info["reward_task"]
        assert not terminated and truncated == (k == 5)


def test_reward_gamma_scales_the_env_reward_only():
    env = schedule_env(reward_gamma=0.9)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros(2))
    assert reward == pytest.approx(0.1 * info["reward_task"]) and info["reward_task"] < 0


@pytest.mark.parametrize("plant", PLANTS)
def test_dead_time_and_voltage_scaling(plant):
    env = schedule_env(plant=plant)
    env.reset(seed=0)
    _, _, _, _, first = env.step(np.array([0.1, -0.2]))
    _, _, _, _, second = env.step(np.zeros(2))
    np.testing.assert_allclose(first["u_dq"], 0.0, atol=1e-9)            # zeros first
    # a dq action of 1 is half the 400 V DC link; GEM rotates the frame, so compare magnitudes
    assert np.linalg.norm(second["u_dq"]) == pytest.approx(np.hypot(0.1, -0.2) * 200.0, rel=1e-9)


@pytest.mark.parametrize("plant", PLANTS)
def test_both_plants_are_the_paper_motor(plant):
    """PI-settled currents satisfy the PMSM steady-state voltage equation with the paper's parameters."""
    i_ref = np.array([-0.3, 0.5])
    infos = run_pi(schedule_env(references=i_ref[None], block_steps=1000, episode_steps=1000,
                                observation_dtype=np.float64, plant=plant), 1000)
    i_d, i_q = infos[-1]["i_dq"]
    np.testing.assert_allclose([i_d, i_q], i_ref * 225.6, atol=1e-6)
    w = 3 * 1000 * 2 * np.pi / 60                                            # electrical speed at 1000 rpm
    expected = [15e-3 * i_d - w * 1.2e-3 * i_q, 15e-3 * i_q + w * (0.37e-3 * i_d + 65.6e-3)]
    np.testing.assert_allclose(infos[-1]["u_dq"], expected, atol=1e-6)


@pytest.mark.parametrize("plant", PLANTS)
def test_no_termination_beyond_the_current_limit(plant):
    env = DriveEnv(episode_steps=400, plant=plant)
    env.reset(seed=1)
    peak = 0.0
    for k in range(400):
        _, _, terminated, truncated, info = env.step(np.array([0.3, 0.6]))
        peak = max(peak, np.abs(info["i_dq"]).max())
        assert not terminated and truncated == (k == 399)
    assert peak > P.i_lim


@pytest.mark.parametrize("plant", PLANTS)
def test_random_references_redrawn_per_episode_and_seeded(plant):
    def references(seed, episodes):
        env = DriveEnv(episode_steps=2, plant=plant)
        obs = [env.reset(seed=seed)[0][2:]]
        obs += [env.reset()[0][2:] for _ in range(episodes - 1)]
        return np.array(obs)

    first = references(3, 40)
    np.testing.assert_array_equal(first, references(3, 40))               # one seed fixes the whole run
    assert not np.array_equal(first, references(4, 40))
    assert len(np.unique(first[:, 0])) == 40                                # a new reference every episode
    assert np.all((-1 <= first[:, 0]) & (first[:, 0] <= 0)) and np.all(np.abs(first[:, 1]) <= 1)
    assert first[:, 1].min() < 0 < first[:, 1].max()


@pytest.mark.parametrize("xi", [0, 5])
def test_sec_and_ddpg_stacks_on_the_drive(xi, sec_config):
    sec = make_agent_env("drive", episode_steps=50, past_measurements=xi, sec=sec_config(), reward_gamma=0.9)
    assert sec.action_space.shape == (4,) and sec.unwrapped.action_space.shape == (2,)
    assert sec.observation_space.shape == (10 + 2 * xi,)
    obs, _ = sec.reset(seed=0)
    action = np.array([0.2, -0.1, 0.5, 0.4], dtype=np.float32)
    obs, _, _, _, info = sec.step(action)
    i, i_ref = obs[0:2], obs[2:4]
    np.testing.assert_allclose(obs[4:6], (i_ref - i) / 2, rtol=1e-6)
    zeta = 0.31 * action[2:]
    np.testing.assert_allclose(info["u_applied"], action[:2] + zeta, rtol=1e-6)
    np.testing.assert_allclose(obs[6:10], np.concatenate([action[:2], zeta]), rtol=1e-6)
    if xi:
        obs, *_ = sec.step(action)
        np.testing.assert_allclose(obs[10:12], i)                           # last step's current is now past
    ddpg = make_agent_env("drive", episode_steps=50, past_measurements=xi, sec=None, reward_gamma=0.9)
    assert ddpg.action_space.shape == (2,) and ddpg.observation_space.shape == (8 + 2 * xi,)


@pytest.mark.parametrize("plant", PLANTS)
def test_sb3_env_checker_passes(sec_config, plant):
    check_env(DriveEnv(episode_steps=20, plant=plant), warn=False)
    check_env(wrap_for_agent(DriveEnv(episode_steps=20, plant=plant), past_measurements=5, sec=sec_config()),
              warn=False)


def test_stored_reference_set_is_the_papers_feasible_design():
    references = stored_references()
    assert references.shape == (20, 2)
    assert np.all(feasible_reference_density(references.T) > 0)            # i_sd <= 0, |i| <= i_lim


def test_dessca_reference_sets_are_reproducible():
    state = np.random.get_state()[1].copy()
    first = draw_references(3, seed=7)
    np.testing.assert_array_equal(first, draw_references(3, seed=7))
    assert not np.allclose(first, draw_references(3, seed=8))
    assert np.all(feasible_reference_density(first.T) > 0)
    np.testing.assert_array_equal(np.random.get_state()[1], state)       # numpy's global stream untouched


def test_drawing_references_leaves_logging_and_the_working_directory_alone(tmp_path, monkeypatch):
    import logging

    monkeypatch.chdir(tmp_path)
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    draw_references(2, seed=3)
    assert root.handlers == handlers and root.level == level
    assert list(tmp_path.iterdir()) == []                                 # pyswarms' ./report.log is gone


def test_pi_gains_are_the_symmetrical_optimum():
    pi = DrivePI()
    np.testing.assert_allclose(pi.kp, [0.925, 3.0])                      # L / (4 ts) [V/A]
    np.testing.assert_allclose(pi.kp / pi.ki, 1.6e-3)                    # reset time 16 ts [s]


def test_pi_anti_windup_limits_the_overshoot_after_saturation():
    def peak_and_final(anti_windup_gain):
        env = schedule_env(references=[[-0.1, 0.96]], block_steps=300, episode_steps=300, observation_dtype=np.float64)
        pi = DrivePI(anti_windup_gain=anti_windup_gain)
        obs, _ = env.reset(seed=0)
        saturated, i_q = 0, []
        for _ in range(300):
            action = pi(obs)
            saturated += np.abs(action).max() >= 1.0
            obs, _, _, _, info = env.step(action)
            i_q.append(info["i_dq"][1] / P.i_lim)
        assert saturated > 5 and i_q[-1] == pytest.approx(0.96, abs=1e-4)
        return max(i_q) - 0.96

    assert peak_and_final(None) < 0.5 * peak_and_final(0.0)              # 0.0: no anti-windup


@pytest.fixture(scope="module")
def pi_reference_changes():
    return get_test_case("drive", "reference-changes").run(DrivePI(), trace=True)


def test_pi_removes_the_steady_state_error(pi_reference_changes):
    rewards = pi_reference_changes.trace["reward_task"].to_numpy().reshape(20, BLOCK_STEPS)
    # a DDPG agent without integral action sits at about -0.12 (paper); the PI's error is ~0 after
    # the transient in every block, far below the paper's -0.0002
    assert rewards[:, 200:].mean(axis=1).min() > -1e-4
    steady_state = get_test_case("drive", "steady-state").metric(rewards.ravel())
    assert -1e-4 < steady_state < 0
    # transients dominate the whole-block score; the windows see them
    assert pi_reference_changes.mean_reward < 100 * steady_state
    assert set(pi_reference_changes.window_rewards) == set(REFERENCE_CHANGE_WINDOWS)
    assert all(value < pi_reference_changes.mean_reward for value in pi_reference_changes.window_rewards.values())


def test_trace_scores_each_step_against_its_reference(pi_reference_changes):
    trace = pi_reference_changes.trace
    references = stored_references() * P.i_lim
    np.testing.assert_allclose(trace.loc[trace["step"] == 500, ["i_ref_d", "i_ref_q"]].to_numpy()[0], references[0])
    np.testing.assert_allclose(trace.loc[trace["step"] == 501, ["i_ref_d", "i_ref_q"]].to_numpy()[0], references[1])
    error = np.abs(trace[["i_ref_d", "i_ref_q"]].to_numpy() - trace[["i_d", "i_q"]].to_numpy()) / P.i_lim
    # amperes back to normalised units round at 1e-16, which the square root lifts to ~1e-8
    np.testing.assert_allclose(trace["reward_task"], -0.5 * np.sqrt(error).sum(axis=1), atol=1e-7)


def test_control_metrics_match_the_trace(pi_reference_changes):
    """Every step is scored here (one block = the episode): RMS and offset of i* - i [A] from the trace."""
    trace, result = pi_reference_changes.trace, pi_reference_changes
    error = trace[["i_ref_d", "i_ref_q"]].to_numpy() - trace[["i_d", "i_q"]].to_numpy()
    assert result.rms_error == pytest.approx(np.sqrt(np.mean(error**2)))
    assert result.offset == pytest.approx({"i_d": abs(error[:, 0].mean()), "i_q": abs(error[:, 1].mean())})
    # no measurement noise on the drive: no noise-free column or metric that repeats the task reward
    assert "reward_noise_free" not in trace.columns and "mean_reward_noise_free" not in result.summary()
    assert not result.measurement_noise and result.mean_reward_noise_free == result.mean_reward


@pytest.mark.slow
def test_cli_drive_json(capsys):
    assert main(["evaluate", "--env", "drive", "--controller", "pi", "--testcase", "steady-state", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)[0]
    assert result["test_case"] == "steady-state" and -1e-4 < result["mean_reward"] < 0
    assert "mean_reward_noise_free" not in result
    assert main(["evaluate", "--benchmark", "drive", "--testcase", "steady-state"]) == 0
    header = capsys.readouterr().out.splitlines()[0]
    assert "mean_reward" in header and "noise_free" not in header and "nan" not in header
    # the reference simulator on request; the two plants agree to 2e-9 here (tests/test_drive_plant.py)
    assert main(["evaluate", "--env", "drive", "--testcase", "steady-state", "--option", "plant=gem", "--json"]) == 0
    on_gem = json.loads(capsys.readouterr().out)[0]
    assert on_gem["mean_reward"] == pytest.approx(result["mean_reward"], abs=2e-9)
    assert on_gem["mean_reward"] != result["mean_reward"]


@pytest.mark.parametrize("make, message", [
    (lambda: DriveEnv(random_references=False, references=[[-0.2, 1.5]]), "must lie in [-1, 1]"),
    (lambda: DriveEnv(random_references=False, references=[-0.2, 0.5]), "shape (n, 2)"),
    (lambda: DriveEnv(random_references=False), "either random_references=True or a reference schedule"),
    (lambda: DriveEnv(references=[[-0.2, 0.5]]), "not both"),
    (lambda: DriveEnv(solver="rk4", plant="gem"), "solver must be one of"),
    (lambda: DriveEnv(solver="euler"), "pass it with plant=.gem."),
    (lambda: DriveEnv(plant="fmu"), "plant = 'fmu' must be one of vector, gem"),
    (lambda: get_test_case("drive", "steady-state", plant="fmu"), "plant = .fmu. must be one of vector, gem"),
    (lambda: DriveEnv(episode_steps=0), "episode_steps"),
    (lambda: get_test_case("drive", "load-steps"), "unknown drive test case 'load-steps'"),
    (lambda: draw_references(0), "number of references"),
])
def test_bad_input_is_rejected_where_it_enters(make, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        make()


def test_bad_action_is_rejected():
    env = DriveEnv()
    env.reset(seed=0)
    with pytest.raises(InputError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(InputError, match="finite"):
        env.step(np.array([np.nan, 0.0]))


def test_cli_unknown_drive_test_case_is_one_line_and_exit_2(capsys):
    assert main(["evaluate", "--env", "drive", "--testcase", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown drive test case 'nope'" in err and len(err.strip().splitlines()) == 1


def test_drive_hpo_set_is_seeded_and_separate_from_the_test_references():
    case = get_test_case("drive", "hpo", episodes=3, episode_steps=300)
    first, second = case.run(DrivePI(), trace=True), case.run(DrivePI(), trace=True)
    assert first.mean_reward == second.mean_reward
    references = first.trace.groupby("episode")[["i_ref_d", "i_ref_q"]].agg(["min", "max"])
    # one constant reference per episode, a different one in each episode
    assert (references.xs("min", axis=1, level=1) == references.xs("max", axis=1, level=1)).all().all()
    assert references.xs("min", axis=1, level=1).drop_duplicates().shape[0] == 3
    assert first.mean_reward > -0.1   # the PI tracks the training references too
