"""Load process, profiles and the package data copies."""
import hashlib

import numpy as np
import pytest

from envs.data import package_data
from envs.errors import InputError
from envs.grid.load import LoadProcess, LoadProcessParams, ProfileLoad, read_load_profile


def test_load_process_is_reproducible_and_bounded():
    a = LoadProcess().sample_profile(20_000, seed=11)
    b = LoadProcess().sample_profile(20_000, seed=11)
    c = LoadProcess().sample_profile(20_000, seed=12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.min() >= 14.0 and a.max() <= 200.0


def test_load_process_without_events_has_ou_stationary_statistics():
    # Vasicek: stationary mean eta and variance sigma^2 / (2 lambda) (Euler step: ~1 % bias at lambda dt = 0.08)
    params = LoadProcessParams(event_probability=0.0, mean_low_ohm=100.0, mean_high_ohm=100.0)
    values = LoadProcess(params).sample_profile(400_000, seed=5)[1000:]
    assert values.mean() == pytest.approx(100.0, abs=0.05)
    expected_var = 40.0**2 / (2 * 800.0) / (1 - 800.0 * 1e-4 / 2)
    assert values.var() == pytest.approx(expected_var, rel=0.05)


def test_load_process_events_change_the_mean():
    values = LoadProcess().sample_profile(100_000, seed=3)
    # with ~200 events in 1e5 steps, the 1000-step means wander over the whole range
    block_means = values.reshape(100, 1000).mean(axis=1)
    assert block_means.max() - block_means.min() > 50.0


def test_profile_load_replays_and_holds_last_value():
    load = ProfileLoad(np.array([10.0, 20.0, 30.0]))
    load.reset(np.random.default_rng(0))
    assert [load.next_ohm() for _ in range(5)] == [10.0, 20.0, 30.0, 30.0, 30.0]
    load.reset(np.random.default_rng(0))
    assert load.next_ohm() == 10.0


@pytest.mark.parametrize("content, message", [
    ("step,r_load_ohm\n0,10\n1,-3\n", "finite value >= 0.01 Ohm"),
    ("step,r_load_ohm\n0,10\n1,nan\n", "finite value >= 0.01 Ohm"),
    ("step,resistance\n0,10\n", "expected columns"),
    ("step,r_load_ohm\n0,10\n2,10\n", "without gaps"),
    ("step,r_load_ohm\n", "no rows"),
    ("", "not a readable CSV"),
])
def test_malformed_profile_is_rejected(tmp_path, content, message):
    path = tmp_path / "profile.csv"
    path.write_text(content)
    with pytest.raises(InputError, match=message):
        read_load_profile(path)


# SHA-256 of the data files the project was given (the shared data folder, 2026-12-18): the
# package's copies must stay byte for byte those files, with or without the folder beside the checkout
GIVEN_DATA_SHA256 = {
    "drive_test_references.csv": "6eb119e3acdef2aa9731fa40dbb1a161d270b0be68be6ffe6485cd188139705c",
    "grid_load_steps_1s.csv": "ac60f0f10b496b7613d5bba5829ff85a5383f04787d7f82d02f4978dc37c1cf0",
    "grid_steady_state_loads.csv": "c3f76dca70d54c60545ffad4cf71df36cdc77df540caa89d6779cbcd87cdfa35",
}


def test_package_data_are_unchanged_copies():
    for name, digest in GIVEN_DATA_SHA256.items():
        assert hashlib.sha256(package_data(name).read_bytes()).hexdigest() == digest, name
