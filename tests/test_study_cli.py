"""The study CLI as a user meets it (issue 14): list, trials, --version, SEC_HPO_STORAGE, the
start and progress lines, the names of searched parameters, the seed in `best`, bad input
refused before anything is written, damaged and read-only databases, concurrent launches and
bounded error lines. PI studies (no training) keep it fast."""
import dataclasses
import hashlib
import os
import re
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import optuna
import pandas as pd
import pytest
import yaml

from envs.errors import InputError
from envs.grid.pi import GridPIGains
from hpo.agents import schema
from hpo.cli.main import main
from hpo.execution import lease, storage, urls
from hpo.studies import definition as definition_module
from hpo.studies import definition as study_definition
from hpo.studies import engine
from hpo.studies import engine as study_engine
from hpo.studies import results as study_results
from hpo.studies.agent_problem import AgentProblem
from hpo.studies.pi_problem import PIProblem

from helpers import LR_FLOOR, REPO, one_error_line, pi_study, url_of

ENV = {**os.environ, "PYTHONPATH": str(REPO)}


def finished_study(tmp_path: Path, **options) -> str:
    """A finished one-worker PI study in tmp_path/studies.db; returns its URL."""
    path = pi_study(tmp_path / "pi.yaml", workers=1, episodes=1, episode_steps=50, **options)
    study_engine.launch(path, storage_url=url_of(tmp_path))
    return url_of(tmp_path)


@pytest.fixture(scope="module")
def shared_study(tmp_path_factory) -> str:
    """One finished 6-trial PI study for the tests that only read it (they copy it first)."""
    return finished_study(tmp_path_factory.mktemp("shared"))


@pytest.fixture
def study_copy(shared_study, tmp_path) -> str:
    """A private copy of the shared study at tmp_path/studies.db; returns its URL."""
    checkpointed_copy(shared_study, tmp_path).rename(tmp_path / "studies.db")
    return url_of(tmp_path)


def checkpointed_copy(url: str, directory: Path) -> Path:
    """The study database as one file (WAL folded in), copied to `directory`."""
    source = storage.database_file(url)
    with sqlite3.connect(source) as connection:
        connection.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    directory.mkdir(exist_ok=True)
    return Path(shutil.copy(source, directory / "copy.db"))


# --- item 5: --version, list, trials, SEC_HPO_STORAGE -------------------------------------------------

@pytest.mark.slow
def test_version_list_trials_and_the_storage_environment_variable(tmp_path, monkeypatch, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert re.fullmatch(r"sec-hpo \d+\.\d+\S*\n", capsys.readouterr().out)

    # no --storage anywhere: every command uses $SEC_HPO_STORAGE
    monkeypatch.setenv(urls.URL_ENV, url_of(tmp_path))
    monkeypatch.chdir(tmp_path)
    assert main(["study", "launch", str(pi_study(tmp_path / "pi.yaml", trials=5, workers=1, episodes=1,
                                                    episode_steps=50))]) == 0
    assert not (tmp_path / urls.DEFAULT_FILE).exists() and (tmp_path / "studies.db").exists()
    trials = optuna.load_study(study_name="pi", storage=url_of(tmp_path)).get_trials()
    capsys.readouterr()

    assert main(["study", "list"]) == 0
    best = max(t.value for t in trials)
    assert capsys.readouterr().out == f"pi  grid pi  budget 5  COMPLETE 5  best {best:.6g}\n"

    assert main(["study", "trials", "pi", "--top", "3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    ranked = sorted(trials, key=lambda t: -t.value)[:3]
    assert len(lines) == 4 and lines[0].split() == ["trial", "value", "seed", "state", "params"]
    for line, trial in zip(lines[1:], ranked):
        number, value, seed, state, params = line.split(maxsplit=4)
        assert (int(number), float(value), int(seed), state) == (
            trial.number, pytest.approx(trial.value, rel=1e-5), trial.user_attrs["seed"], "COMPLETE")
        assert "voltage_ki=" in params
    assert main(["study", "trials", "pi", "--top", "0"]) == 2
    assert "--top = 0 must be an integer >= 1" in one_error_line(capsys)
    assert "SEC_HPO_STORAGE" in subprocess.run([sys.executable, "-m", "hpo.cli", "study", "list", "--help"],
                                               env=ENV, capture_output=True, text=True).stdout


# --- item 6: the start line, progress lines with the time left, the workers warning ---------------------

@pytest.mark.slow
def test_launch_and_resume_print_a_start_line(tmp_path, caplog, capfd):
    caplog.set_level("INFO", logger=engine.log.name)
    finished_study(tmp_path, trials=3)
    study_engine.resume("pi", storage_url=url_of(tmp_path), trials=5)
    assert [r.getMessage() for r in caplog.records if "to run" in r.getMessage()] == [
        "study pi: 3 trials to run (0/3 finished) on 1 worker process",
        "study pi: 2 trials to run (3/5 finished) on 1 worker process"]
    output = capfd.readouterr()
    assert "\r" not in output.out + output.err          # the workers' lines too: no progress-bar floods


def test_progress_lines_give_the_time_left_at_the_pace_so_far(monkeypatch, caplog):
    study = optuna.create_study(study_name="s", direction="maximize")
    clock = [1000.0]
    monkeypatch.setattr(engine.time, "monotonic", lambda: clock[0])
    progress = engine.Progress(study, budget=20)        # a line every 2 finished trials
    caplog.set_level("INFO", logger=engine.log.name)
    for finished in range(1, 20):
        clock[0] += 10.0                               # one trial per 10 s
        study.add_trial(optuna.trial.create_trial(value=0.0))
        progress()
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "study s: 2/20 finished, about 3 min left"      # 180 s left at 10 s per trial
    assert lines[-1] == "study s: 18/20 finished, about 20 s left"
    assert len(lines) == 9


def test_more_workers_than_cores_is_warned(tmp_path, monkeypatch, caplog):
    study = optuna.create_study(study_name="s")
    definition = study_definition.load_definition(pi_study(tmp_path / "pi.yaml", workers=3))
    monkeypatch.setattr(engine.os, "cpu_count", lambda: 2)
    caplog.set_level("INFO", logger=engine.log.name)
    engine._start_line(study, definition)
    assert [r.getMessage() for r in caplog.records if r.levelname == "WARNING"] == [
        "study s: 3 workers on 2 CPU cores; each worker is a process of about 190 MB (0.6 GB in all) "
        "and they share the cores"]


# --- item 4: the trial's seed in `best --out` -----------------------------------------------------

def agent_definition(**objective):
    return study_definition.parse_definition({
        "benchmark": "grid", "method": "sec-ddpg", "budget_steps": 1000, "search": ["learning_rate", "lr_decay_end"],
        "fixed": {"lr_decay_start": 0.2, "critic_neurons": 16, **LR_FLOOR},
        "objective": {"options": {"episodes": 1}, **objective}})


def agent_trial(seed: int, seeds: list[int]) -> optuna.trial.FrozenTrial:
    distributions = {"learning_rate": optuna.distributions.FloatDistribution(1e-6, 5e-2, log=True),
                     "lr_decay_duration": optuna.distributions.FloatDistribution(0.0, 1.0)}
    return optuna.trial.create_trial(params={"learning_rate": 1e-3, "lr_decay_duration": 0.25},
                                     distributions=distributions, value=-0.1,
                                     user_attrs={"seed": seed, "seeds": seeds})


@pytest.mark.parametrize("seeds_per_trial, seeds", [(1, [7]), (3, [11, 12, 13])])
def test_best_run_file_of_an_agent_study_carries_the_seed(seeds_per_trial, seeds):
    definition = agent_definition(seeds_per_trial=seeds_per_trial)
    data = definition.problem.best_run_file(definition, agent_trial(7, seeds))
    assert data["seed"] == seeds[0]
    assert data["config"]["lr_decay_end"] == pytest.approx(0.2 + 0.25 * 0.8)
    # the rest of the run file is what hpo.agents.schema validates
    spec = schema.RunSpec(**{key: value for key, value in data.items() if key != "seed"})
    assert spec.config == data["config"]


# --- item 7: parameter names explained, export with every setting, the format in the README --------------

def test_agent_trial_config_resolves_the_sampled_names_and_keeps_fixed_fields():
    definition = agent_definition()
    config = definition.problem.trial_config(agent_trial(0, [0]))
    assert set(config) == set(schema.validate({}, "sec-ddpg"))
    assert config["lr_decay_end"] == pytest.approx(0.4) and "lr_decay_duration" not in config
    assert config["critic_neurons"] == 16 and config["lr_decay_start"] == 0.2
    assert config["gamma"] == schema.FIELDS["gamma"].default


@pytest.mark.slow
def test_export_has_every_setting_of_each_trial(tmp_path):
    url = finished_study(tmp_path, trials=3, fixed={"anti_windup_gain": 2.0})
    frame = pd.read_csv(study_results.export("pi", fmt="csv", out=tmp_path / "t.csv", storage_url=url))
    gains = [f.name for f in dataclasses.fields(GridPIGains)]
    assert {f"config_{name}" for name in gains} <= set(frame.columns)
    assert (frame["config_anti_windup_gain"] == 2.0).all()
    assert (frame["config_voltage_ki"] == frame["params_voltage_ki"]).all()
    assert (frame["config_current_limit_a"] == GridPIGains.current_limit_a).all()


def test_help_explains_the_sampled_parameter_names():
    for command in ("export", "trials"):
        out = subprocess.run([sys.executable, "-m", "hpo.cli", "study", command, "--help"], env=ENV,
                             capture_output=True, text=True).stdout
        text = " ".join(out.split())
        for name in ("lr_decay_duration", "lr_decay_end", "final_lr_ratio", "final_learning_rate"):
            assert name in text


def readme_definition_section() -> str:
    text = (REPO / "README.md").read_text()
    return text.split("### Study definition files", 1)[1].split("\n### ", 1)[0]


def test_readme_documents_every_study_definition_key():
    section = readme_definition_section()
    example = yaml.safe_load(re.search(r"```yaml\n(.*?)```", section, re.S).group(1))
    # the documented example is a valid definition
    parsed = study_definition.parse_definition(example)
    assert parsed.method == "sec-ddpg" and parsed.workers == definition_module.StudyDefinition.workers
    keys = [*definition_module.COMMON_KEYS, *AgentProblem.KEYS, *PIProblem.KEYS]
    nested = {"sampler": definition_module.SamplerSpec, "objective": definition_module.ObjectiveSpec,
              "lease": lease.LeasePolicy}
    for key in keys:
        assert re.search(rf"^\s*{key}:", section, re.M), key
    for prefix, spec in nested.items():
        for f in dataclasses.fields(spec):
            assert f.name in section, f"{prefix}.{f.name}"
    for options in definition_module.PRUNER_OPTIONS.values():
        for option in options:
            assert option in section, option


# --- item 13: everything checked before anything is written ----------------------------------------

@pytest.mark.slow
def test_the_largest_seed_runs_its_second_trial_and_resumes(tmp_path):
    url = finished_study(tmp_path, trials=2, seed=2**32 - 1)
    assert study_engine.resume("pi", storage_url=url, trials=3).finished == 3
    trials = optuna.load_study(study_name="pi", storage=url).get_trials()
    assert [t.user_attrs["seed"] for t in trials] == [2**32 - 1, 0, 1]


@pytest.mark.parametrize("change, flags, message", [
    ({"seed": 1e23}, [], "seed = 1e+23 must be an integer in [0, 4294967295]"),
    ({"seed": 2**32}, [], "seed = 4294967296 must be an integer in [0, 4294967295]"),
    ({}, ["--workers", "100000000000"], "--workers = 100000000000 must be an integer in [1, 4096]"),
    ({"objective": {"options": {"episodes": 0}}}, [], "episodes = 0 must be an integer"),
    ({"objective": {"options": {"episode_steps": -5}}}, [], "episode_steps = -5 must be an integer"),
])
def test_bad_values_are_refused_before_the_study_exists(tmp_path, capsys, change, flags, message):
    definition = {**yaml.safe_load(pi_study(tmp_path / "pi.yaml").read_text()), **change}
    (tmp_path / "pi.yaml").write_text(yaml.safe_dump(definition))
    before = sorted(os.listdir(tmp_path))
    assert main(["study", "launch", str(tmp_path / "pi.yaml"), "--storage", url_of(tmp_path), *flags]) == 2
    assert message in one_error_line(capsys)
    assert sorted(os.listdir(tmp_path)) == before


# --- item 11: two launches of one new name at once ------------------------------------------------------

@pytest.mark.slow
def test_two_launches_of_one_new_name_at_once(tmp_path):
    path = pi_study(tmp_path / "pi.yaml", trials=1, workers=1, episodes=1, episode_steps=20)
    for attempt in range(3):
        url = f"sqlite:///{tmp_path / f'race{attempt}.db'}"
        argv = [sys.executable, "-m", "hpo.cli", "study", "launch", str(path), "--name", "same", "--storage", url]
        launches = [subprocess.Popen(argv, cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True) for _ in range(2)]
        results = [(p.wait(timeout=300), *p.communicate()) for p in launches]
        assert sorted(code for code, _, _ in results) == [0, 2], results
        loser_err = next(err for code, _, err in results if code == 2)
        assert loser_err.count("\n") == 1 and "study 'same' already exists" in loser_err, loser_err
        assert len(optuna.load_study(study_name="same", storage=url).trials) == 1


def test_the_name_check_race_is_one_error(tmp_path, monkeypatch):
    opened = storage.open_storage(url_of(tmp_path), create=True)
    storage.create_study(opened, "same")
    monkeypatch.setattr(storage, "study_names", lambda _: [])     # the other process created it after our check
    with pytest.raises(InputError, match="created by another process"):
        storage.create_study(opened, "same")


# --- item 14: storage errors at the CLI boundary, read-only databases, output paths -------------------

def damaged_copy(url: str, directory: Path) -> Path:
    path = checkpointed_copy(url, directory)
    with path.open("r+b") as file:
        file.seek(4096)                   # past the header page: opening works, the first query fails
        file.write(b"\xff" * 8192)
    return path


@pytest.mark.parametrize("command", [["status", "pi"], ["list"], ["trials", "pi"], ["resume", "pi"],
                                     ["export", "pi", "--format", "csv", "--out", "x.csv"],
                                     ["best", "pi", "--out", "x.yaml"]])
@pytest.mark.slow
def test_a_storage_that_is_not_a_database_or_is_damaged_is_one_line(tmp_path, capsys, command, study_copy):
    url = study_copy
    text = tmp_path / "text.db"
    text.write_text("not a database\n")
    damaged = damaged_copy(url, tmp_path / "damaged")
    capsys.readouterr()
    for path, words in ((text, "file is not a database"), (damaged, "is damaged (database disk image is malformed)")):
        assert main(["study", *command, "--storage", f"sqlite:///{path}"]) == 2
        assert words in one_error_line(capsys)
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "x.yaml").exists()


def fingerprint(directory: Path) -> dict[str, tuple[str, int]]:
    return {p.name: (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) for p in directory.iterdir()}


def test_read_only_commands_write_nothing_beside_the_database(tmp_path, capsys, study_copy):
    url = study_copy
    copy = checkpointed_copy(url, tmp_path / "ro")
    before = fingerprint(copy.parent)
    ro_url = f"sqlite:///{copy}"
    for command in (["status", "pi"], ["list"], ["trials", "pi"],
                    ["export", "pi", "--format", "csv", "--out", str(tmp_path / "t.csv")],
                    ["best", "pi", "--out", str(tmp_path / "b.yaml")]):
        assert main(["study", *command, "--storage", ro_url]) == 0, capsys.readouterr().err
    assert fingerprint(copy.parent) == before           # same bytes, same mtime, no -wal or -shm made
    assert len(pd.read_csv(tmp_path / "t.csv")) == 6


def read_only_mount(tmp_path: Path) -> list[str] | None:
    """A command prefix that runs its command with tmp_path/ro bind-mounted read-only at tmp_path/mnt."""
    if shutil.which("unshare") is None:
        return None
    (tmp_path / "mnt").mkdir()
    script = f"mount --bind {tmp_path / 'ro'} {tmp_path / 'mnt'} && mount -o remount,bind,ro {tmp_path / 'mnt'} " \
             "&& exec \"$@\""
    probe = subprocess.run(["unshare", "-m", "sh", "-c", script, "sh", "touch", str(tmp_path / "mnt" / "x")],
                           capture_output=True, text=True)
    if "Read-only file system" not in probe.stderr:
        return None
    return ["unshare", "-m", "sh", "-c", script, "sh"]


@pytest.mark.slow
def test_read_only_mount(tmp_path, study_copy):
    url = study_copy
    checkpointed_copy(url, tmp_path / "ro")
    prefix = read_only_mount(tmp_path)
    if prefix is None:
        pytest.skip("cannot bind-mount read-only here (unshare -m needs CAP_SYS_ADMIN)")
    mounted = f"sqlite:///{tmp_path / 'mnt' / 'copy.db'}"
    commands = [(["status", "pi"], 0, ""), (["list"], 0, ""), (["trials", "pi"], 0, ""),
                (["export", "pi", "--format", "csv", "--out", "t.csv"], 0, ""),
                (["export", "pi", "--format", "csv", "--out", str(tmp_path / "mnt" / "t.csv")], 2,
                 "--out: cannot write"),
                (["best", "pi", "--out", str(tmp_path / "mnt" / "b.yaml")], 2, "--out: cannot write"),
                (["resume", "pi"], 2, "is not a writable file")]
    # one process (inside the mount namespace) runs every command; a line on stderr separates them
    script = "import sys\nfrom hpo.cli.main import main\n" + "".join(
        f"print('rc', main({['study', *argv, '--storage', mounted]!r}))\nprint('--', file=sys.stderr)\n"
        for argv, _, _ in commands)
    result = subprocess.run([*prefix, sys.executable, "-c", script], cwd=tmp_path, env=ENV, capture_output=True,
                            text=True, timeout=300)
    codes = [int(line.split()[1]) for line in result.stdout.splitlines() if line.startswith("rc ")]
    errors = result.stderr.split("--\n")
    assert codes == [code for _, code, _ in commands], result.stderr
    for (argv, code, message), err in zip(commands, errors):
        if code == 2:
            assert err.count("\n") == 1 and message in err, (argv, err)


@pytest.mark.parametrize("command", [["export", "pi", "--format", "csv"], ["best", "pi"]])
def test_an_output_path_on_a_directory_is_one_line(tmp_path, capsys, command, study_copy):
    url = study_copy
    (tmp_path / "out").mkdir()
    capsys.readouterr()
    assert main(["study", *command, "--out", str(tmp_path / "out"), "--storage", url]) == 2
    assert f"{tmp_path / 'out'} is a directory" in one_error_line(capsys)
    assert main(["study", *command, "--out", str(tmp_path / "missing" / "x"), "--storage", url]) == 2
    assert "does not exist" in one_error_line(capsys)


# --- item 15: bounded names and messages ----------------------------------------------------------

@pytest.mark.parametrize("name", ["../evil", "a/b", "..", "tab\tname"])
def test_study_names_that_are_paths_are_refused(tmp_path, capsys, name):
    path = pi_study(tmp_path / "pi.yaml", trials=1, workers=1)
    before = sorted(os.listdir(tmp_path))
    assert main(["study", "launch", str(path), "--name", name, "--storage", url_of(tmp_path)]) == 2
    assert "no path separators" in one_error_line(capsys)
    # a study of that name made by another tool (plain optuna) is not exported outside the directory
    optuna.create_study(study_name=name, storage=url_of(tmp_path))
    assert main(["study", "export", name, "--format", "csv", "--storage", url_of(tmp_path)]) == 2
    assert "no path separators" in one_error_line(capsys)
    assert set(os.listdir(tmp_path)) - set(before) <= {"studies.db", "studies.db-wal", "studies.db-shm"}
    assert not (tmp_path.parent / "evil_trials.csv").exists()


@pytest.mark.parametrize("field", ["sampler: {name: VALUE}", "objective: {test_case: VALUE}",
                                   "search: {voltage_ki: {low: 1, high: VALUE}}", "seed: DIGITS"])
@pytest.mark.slow
def test_error_lines_shorten_long_values(tmp_path, capsys, field):
    search = "" if field.startswith("search") else "search: {voltage_ki: {low: 1, high: 2}}\n"
    text = "benchmark: grid\nmethod: pi\n" + search + field.replace("VALUE", "x" * 900_000).replace("DIGITS",
                                                                                                    "9" * 900_000)
    (tmp_path / "long.yaml").write_text(text + "\n")
    assert main(["study", "launch", str(tmp_path / "long.yaml"), "--storage", url_of(tmp_path)]) == 2
    err = one_error_line(capsys)
    assert len(err) < 500, err[:1000]
    assert not (tmp_path / "studies.db").exists()
