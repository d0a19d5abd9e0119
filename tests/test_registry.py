"""The benchmark registry: a third benchmark is its own object plus one registry entry; the CLI
lists and runs it. Listing the benchmarks imports no simulator."""
import json
import re
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from envs import registry, testcases
from envs.benchmark import Benchmark, Signal
from envs.errors import InputError
from envs.plant import check_action, clip_unit
from hpo.cli.main import main

REFERENCE = 0.5


class LagPlant(gym.Env):
    """First-order lag y+ = (y + u) / 2 towards a constant reference, following the plant contract."""

    n_tracked = 1
    ts_s = 0.5
    has_measurement_noise = False

    def __init__(self, episode_steps: int = 20, reward_gamma: float = 0.0):
        self.episode_steps, self.reward_gamma = episode_steps, reward_gamma
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.y, self.steps = 0.0, 0
        return np.array([self.y, REFERENCE], np.float32), {}

    def step(self, action):
        u = clip_unit(check_action(action, self.action_space, "LagPlant"))[0]
        self.y = (self.y + u) / 2.0
        self.steps += 1
        error = REFERENCE - self.y
        info = {"reward_task": -abs(error), "reward_noise_free": -abs(error), "tracking_error": np.array([error])}
        return (np.array([self.y, REFERENCE], np.float32), -abs(error) * (1 - self.reward_gamma), False,
                self.steps >= self.episode_steps, info)


def hold_case() -> testcases.TestCase:
    return testcases.TestCase("hold", "lag", ("y",), lambda: LagPlant(episode_steps=20), [0])


class LagBenchmark(Benchmark):
    name = "lag"
    description = "a first-order lag (test only)"
    tracked_signals = (Signal("y", "y_ref", "V"),)
    test_cases = {"hold": hold_case}

    def make_plant_env(self, *, episode_steps, reward_gamma=0.0, training=True, **plant_kwargs):
        return LagPlant(episode_steps, reward_gamma)

    def make_baseline(self, gains=None):
        return lambda obs: np.array([REFERENCE])   # the steady-state input of the lag


@pytest.fixture
def lag_registered(monkeypatch):
    monkeypatch.setitem(registry._BENCHMARKS, "lag", LagBenchmark())


def test_a_third_benchmark_is_listed_and_run_by_evaluate(lag_registered, capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "{grid,drive,lag}" in help_text and "lag: hold" in help_text
    assert main(["evaluate", "--benchmark", "lag", "--testcase", "hold", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)[0]
    # constant u = 1/2 from y = 0: y_k = (1 - 2^-k)/2, so the error after step k is 2^-(k+1)
    errors = 0.5 ** (np.arange(1, 21) + 1)
    assert result["mean_reward"] == pytest.approx(-errors.mean())
    assert result["rms_error"] == pytest.approx(np.sqrt(np.mean(errors**2)))
    assert result["offset_y"] == pytest.approx(errors.mean())


def test_unknown_benchmark_and_bad_test_case_options_are_input_errors(capsys):
    with pytest.raises(InputError, match="unknown benchmark 'nope'; choose one of grid, drive"):
        registry.get_benchmark("nope")
    with pytest.raises(InputError, match="grid test case 'hpo'.*episodez"):
        registry.get_test_case("grid", "hpo", episodez=3)
    with pytest.raises(InputError, match="unknown grid test case 'profil'"):
        registry.get_test_case("grid", "profil", path="x.csv")
    with pytest.raises(SystemExit):
        main(["evaluate", "--benchmark", "lag"])
    assert "invalid choice: 'lag'" in capsys.readouterr().err


def test_listing_benchmarks_and_their_test_cases_imports_no_simulator():
    code = ("import sys; from hpo.cli.main import build_parser; build_parser(); "
            "print(sorted(m for m in ('gym_electric_motor', 'torch', 'envs.drive.env', 'envs.grid.env') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("benchmark, case, options, message", [
    ("grid", "hpo", {"episodes": 0}, "episodes = 0 must be an integer in [1, 100000]"),
    ("grid", "hpo", {"episode_steps": -5}, "episode_steps = -5 must be an integer in [1, 100000000]"),
    ("grid", "hpo", {"episodes": 2.5}, "episodes = 2.5 must be"),
    ("grid", "hpo", {"episodes": "3"}, "episodes = '3' must be"),
    ("grid", "hpo", {"episodes": True}, "episodes = True must be"),
    ("grid", "validation", {"steps": 0}, "steps = 0 must be an integer in [1, 100000000]"),
    ("grid", "validation", {"steps": 10**9}, "steps = 1000000000 must be"),
    ("drive", "hpo", {"episodes": 0}, "episodes = 0 must be an integer in [1, 100000]"),
    ("drive", "hpo", {"episode_steps": 1.0}, "episode_steps = 1.0 must be"),
])
def test_test_case_counts_are_checked_when_the_test_case_is_built(benchmark, case, options, message):
    """Before anything runs (a study with such options fails at load): the builder refuses them."""
    with pytest.raises(InputError, match=re.escape(f"{benchmark} test case {case!r}: {message}")):
        registry.get_test_case(benchmark, case, **options)
