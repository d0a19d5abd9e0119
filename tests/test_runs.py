"""Run records and run names (hpo.agents.rundir): the config.json round trip, its validation, run_id."""
import json

import pytest

from envs.errors import InputError
from hpo.agents import schema
from hpo.agents.rundir import RunDirectory, RunRecord, read_run_record, run_id
from hpo.cli.main import main


def record(**config):
    spec = schema.RunSpec("grid", "sec-ddpg", "td3", 1234, config)
    return RunRecord.new(spec, seed=3, torch_threads=2, device="cpu")


def written(tmp_path, data):
    (tmp_path / "config.json").write_text(json.dumps(data))
    return tmp_path


def test_a_record_round_trips_through_config_json(tmp_path):
    original = record(tau=0.01, batch_size=64)
    RunDirectory(tmp_path).create(original)
    stored = json.loads((tmp_path / "config.json").read_text())
    # the on-disk keys that earlier runs wrote, so their directories stay readable
    assert list(stored) == ["benchmark", "method", "algo", "seed", "steps", "config", "versions",
                            "git_revision", "torch_threads", "device", "created_utc"]
    back = read_run_record(tmp_path)
    assert back == original
    assert back.spec == schema.RunSpec("grid", "sec-ddpg", "td3", 1234, {"tau": 0.01, "batch_size": 64})


@pytest.mark.parametrize("damage, message", [
    (lambda d: d.pop("device"), "incomplete run record, 'device' is missing"),
    (lambda d: d["config"].pop("gamma"), "config lacks 'gamma'"),
    (lambda d: d.update(algo="ppo"), "algo = 'ppo' is not allowed"),
    (lambda d: d["config"].update(tau=5.0), "tau = 5.0 is out of range"),
    (lambda d: d.update(seed=-1), "seed = -1 must be an integer in [0, 4294967295]"),
    (lambda d: d.update(torch_threads="two"), "torch_threads = 'two' must be an integer >= 1"),
    (lambda d: d.update(config=[]), "a config must be a mapping"),
])
def test_an_invalid_or_incomplete_record_is_refused_naming_the_field(tmp_path, damage, message):
    data = record().to_json()
    damage(data)
    with pytest.raises(InputError, match="config.json: ") as info:
        read_run_record(written(tmp_path, data))
    assert message in str(info.value)


def test_a_record_that_is_not_json_is_refused(tmp_path):
    (tmp_path / "config.json").write_bytes(b'{"benchmark": "gr\xff')
    with pytest.raises(InputError, match="not valid JSON"):
        read_run_record(tmp_path)
    with pytest.raises(InputError, match="a run record is a JSON object"):
        read_run_record(written(tmp_path, [1, 2]))


@pytest.mark.parametrize("command", [["evaluate", "--agent"], ["train", "--no-progress", "--resume", "--out"]])
def test_cli_on_a_damaged_record_gives_one_line_and_exit_2(tmp_path, capsys, command):
    data = record().to_json()
    del data["config"]["tau"]
    written(tmp_path, data)
    assert main([*command, str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "config lacks 'tau'" in err and len(err.strip().splitlines()) == 1


def test_run_id_names_benchmark_method_algo_and_seed():
    assert run_id(schema.RunSpec("grid", "sec-ddpg", "ddpg", 10), 3) == "grid-sec-ddpg-ddpg-seed3"
    assert run_id(schema.RunSpec("drive", "ddpg", "sac", 10), 0) == "drive-ddpg-sac-seed0"
