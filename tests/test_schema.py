"""The hyperparameter schema: the paper's table, validation messages, search space, run files,
and that it is the one home of the defaults."""
import dataclasses
from pathlib import Path

import optuna
import pytest

from envs.errors import InputError
from envs.wrappers import SecConfig
from hpo.agents import build, runfile, schema, search

STUDIES = Path(__file__).resolve().parents[1] / "studies" / "runs"


def test_paper_config_matches_the_papers_absolute_table():
    # the paper gives steps in absolute numbers for N = 5e6; the schema stores fractions of N
    config = schema.paper_config("grid", "sec-ddpg")
    n = schema.PAPER_STEPS
    assert config["lr_decay_start"] * n == pytest.approx(1.375e6)
    assert config["lr_decay_end"] * n == pytest.approx(1.62e6)
    assert config["penalty_p_decay_start"] * n == pytest.approx(1.15e6)
    assert config["penalty_i_decay_start"] * n == pytest.approx(2.75e6)
    assert schema.buffer_samples(config["buffer_size"], n) == 3_870_000
    assert (config["critic_layers"], config["critic_neurons"], config["batch_size"]) == (4, 295, 261)


def test_sec_fields_exist_only_for_sec_ddpg():
    sec = {f.name for f in schema.fields_for("sec-ddpg")}
    ddpg = {f.name for f in schema.fields_for("ddpg")}
    assert sec - ddpg == {"penalty_p", "penalty_i", "penalty_p_decay_start", "penalty_i_decay_start",
                          "integrator_gain", "anti_windup_gain"}
    assert ddpg < sec
    assert set(schema.paper_config("drive", "ddpg")) == ddpg
    # SAC explores with its own stochastic policy: no OU noise fields
    assert {"noise_stiffness", "noise_diffusion"} & set(schema.validate({}, "ddpg", "sac")) == set()


@pytest.mark.parametrize("config, method, message", [
    ({"learning_rate": 0.1}, "sec-ddpg", "learning_rate = 0.1 is out of range [1e-06, 0.05] log"),
    ({"episode_steps": 0}, "ddpg", "episode_steps = 0 is out of range int [1, 5000]"),
    ({"batch_size": 32.5}, "ddpg", "batch_size = 32.5 must be an integer in int [16, 1024]"),
    ({"optimizer": "adam"}, "ddpg", "optimizer = 'adam' is not allowed; choose one of {Adam, SGD, RMSprop}"),
    ({"gamma": "high"}, "ddpg", "gamma = 'high' must be a number"),
    ({"tau": True}, "ddpg", "tau = True must be a number"),
    ({"learning_rat": 1e-3}, "ddpg", "unknown hyperparameter 'learning_rat'"),
    ({"penalty_p": 1.0}, "ddpg", "penalty_p is a SEC hyperparameter; it does not exist for method ddpg"),
    ({"lr_decay_start": 0.5, "lr_decay_end": 0.4}, "ddpg", "lr_decay_end = 0.4 must be in [lr_decay_start = 0.5, 1]"),
    ({"final_learning_rate": 1e-3}, "ddpg", "final_learning_rate = 0.001 must be in [1e-12, learning_rate = 0.000375]"),
])
def test_validation_names_the_field_and_its_range(config, method, message):
    with pytest.raises(InputError) as info:
        schema.validate(config, method)
    assert message in str(info.value)


def test_noise_field_on_sac_and_bad_method_are_rejected():
    with pytest.raises(InputError, match="noise_stiffness is not used by algo sac"):
        schema.validate({"noise_stiffness": 10.0}, "sec-ddpg", "sac")
    with pytest.raises(InputError, match="method = 'ppo' is not allowed"):
        schema.validate({}, "ppo")


def test_validation_converts_yaml_style_values():
    # YAML 1.1 reads 1e-4 as a string; an integral float is a valid int
    config = schema.validate({"tau": "1e-3", "episode_steps": 2000.0}, "ddpg")
    assert config["tau"] == 1e-3 and config["episode_steps"] == 2000 and isinstance(config["episode_steps"], int)


def test_buffer_size_is_a_fraction_of_n_with_the_tables_minimum():
    assert schema.buffer_samples(0.5, 1_000_000) == 500_000
    assert schema.buffer_samples(0.01, 1_000_000) == 20_000      # at least 2e4 samples
    assert schema.buffer_samples(0.5, 5_000) == 5_000            # never more than the whole run


def test_suggest_has_a_static_search_space_and_valid_configs():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    configs = []
    for _ in range(40):
        trial = study.ask()
        configs.append(search.suggest(trial, "sec-ddpg"))
        study.tell(trial, 0.0)
    distributions = [t.distributions for t in study.trials]
    assert all(d == distributions[0] for d in distributions)    # what Optuna's samplers need
    assert "lr_decay_end" not in distributions[0] and "lr_decay_duration" in distributions[0]
    assert distributions[0]["learning_rate"] == optuna.distributions.FloatDistribution(1e-6, 5e-2, log=True)
    for config in configs:
        assert config["lr_decay_start"] <= config["lr_decay_end"] <= 1.0
        assert 1e-12 <= config["final_learning_rate"] <= config["learning_rate"]
    assert len({c["critic_neurons"] for c in configs}) > 10


def test_suggest_maps_derived_parameters_and_respects_fixed_values():
    trial = optuna.trial.FixedTrial({"lr_decay_start": 0.2, "lr_decay_duration": 0.5,
                                     "learning_rate": 1e-3, "final_lr_ratio": 0.1})
    config = search.suggest(trial, "ddpg", searched=["lr_decay_start", "lr_decay_end", "learning_rate",
                                                      "final_learning_rate"], fixed={"batch_size": 64})
    assert config["lr_decay_end"] == pytest.approx(0.2 + 0.5 * 0.8)
    assert config["final_learning_rate"] == pytest.approx(1e-4)
    assert config["batch_size"] == 64 and config["tau"] == schema.FIELDS["tau"].default
    assert "penalty_p" not in config


def test_suggest_rejects_sec_fields_for_ddpg_and_overlaps():
    study = optuna.create_study()
    with pytest.raises(InputError, match="penalty_i is a SEC hyperparameter"):
        search.suggest(study.ask(), "ddpg", searched=["penalty_i"])
    with pytest.raises(InputError, match="gamma is both searched and fixed"):
        search.suggest(study.ask(), "ddpg", searched=["gamma"], fixed={"gamma": 0.9})
    ddpg_space = search.search_fields("ddpg")
    assert "integrator_gain" not in ddpg_space and "learning_starts" not in ddpg_space


def test_study_files_are_valid_and_paper_files_are_the_paper_config():
    # studies/runs/ holds run files only (one agent each); study definitions are in studies/search/
    files = sorted(STUDIES.glob("*.yaml"))
    assert {f.stem for f in files} == {f"{kind}_{b}_{m}" for kind in ("paper", "authors", "small")
                                      for b in ("grid", "drive") for m in ("sec", "ddpg")} \
        | {"tiny_grid_sec", "tiny_drive_sec"}  # the demo pipeline's (studies/paper/demo.yaml)
    for path in files:
        spec = runfile.read_run_file(path)
        if path.stem.startswith("paper_"):
            assert spec.config == schema.paper_config(spec.benchmark, spec.method)
            assert spec.steps == schema.PAPER_STEPS
    authors = runfile.read_run_file(STUDIES / "authors_grid_sec.yaml")
    assert authors.steps == 500_000
    assert authors.config["anti_windup_gain"] == pytest.approx(0.311 * 0.661, abs=1e-4)
    assert authors.config["lr_decay_end"] == pytest.approx(0.275 + 0.324)


def test_run_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        runfile.read_run_file(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("benchmark: grid\nbudget: 10\n")
    with pytest.raises(InputError, match="unknown key 'budget'"):
        runfile.read_run_file(bad)
    bad.write_text("method: ddpg\nconfig:\n  integrator_gain: 0.3\n")
    with pytest.raises(InputError, match="integrator_gain is a SEC hyperparameter"):
        runfile.read_run_file(bad)
    # command-line overrides win over the file, and config overrides merge into it
    bad.write_text("method: ddpg\nsteps: 1000\nconfig:\n  batch_size: 64\n")
    spec = runfile.read_run_file(bad, steps=2000, method=None, config={"tau": "0.01"})
    assert (spec.steps, spec.method, spec.config["batch_size"], spec.config["tau"]) == (2000, "ddpg", 64, 0.01)


SEC_FIELDS = [f.name for f in dataclasses.fields(SecConfig) if f.name != "total_steps"]


def test_sec_config_is_the_schemas_values_for_every_sec_field():
    config = schema.paper_config("grid", "sec-ddpg")
    sec = build.sec_config(config, "sec-ddpg", total_steps=1000)
    assert set(SEC_FIELDS) <= set(schema.FIELDS)                  # named as the schema's fields
    assert {name: getattr(sec, name) for name in SEC_FIELDS} == {name: schema.FIELDS[name].default
                                                                  for name in SEC_FIELDS}
    assert sec.total_steps == 1000
    assert build.sec_config(schema.paper_config("grid", "ddpg"), "ddpg", total_steps=1000) is None


@pytest.mark.parametrize("name", SEC_FIELDS)
def test_a_changed_schema_default_reaches_validate_and_sec_config(name, monkeypatch):
    # no second copy of a default: change the schema's and everything built from a config follows
    old = schema.FIELDS[name]
    new = dataclasses.replace(old, default=old.low + 0.5 * (old.default - old.low))
    monkeypatch.setitem(schema.FIELDS, name, new)
    monkeypatch.setattr(schema, "_FIELDS", [new if f is old else f for f in schema._FIELDS])
    config = schema.validate({}, "sec-ddpg")
    assert config[name] == new.default != old.default
    assert schema.RunSpec(config={}).config[name] == new.default
    assert getattr(build.sec_config(config, "sec-ddpg", total_steps=1000), name) == new.default
