"""Hardening, round 3: special files in run directories, seed lists at the documented limit, the
SQLite WAL, forged cells, --root, labels, a study's problem kept on resume, empty sections,
closed pipes and full disks, lenient numbers, duplicate YAML keys and the help text.

Each bad input ends in one `sec-hpo: error:` line and exit 2, writes nothing and does not hang
(every subprocess has a time limit)."""
import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
import threading
import time

import optuna
import pytest
import yaml

from envs.errors import InputError
from hpo.agents import schema
from hpo.agents.rundir import RunDirectory, read_run_record
from hpo.cli.main import build_parser, main
from hpo.common import files
from hpo.common.yamlfile import read_yaml
from hpo.execution import storage
from hpo.sweeps.cell import COMPLETE_MARKER, read_cell, result_checksum
from hpo.sweeps.cells import Cell, cell_key
from hpo.sweeps.problem import SweepProblem
from hpo.sweeps.results import SweepStatus
from hpo.sweeps.variants import file_label

from helpers import REPO, one_error_line, pi_study, running_trials, sweep_run_file, url_of

LIMIT_S = 60


def cli(*args, cwd, **options):
    return subprocess.run([sys.executable, "-m", "hpo.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=LIMIT_S, env={**os.environ, "PYTHONPATH": str(REPO)}, **options)


# 1. special files --------------------------------------------------------------------------------

def _with_timeout(call, seconds=10):
    """call()'s result or exception; fails the test if it has not returned in `seconds` (a FIFO blocks)."""
    box = {}

    def target():
        try:
            box["value"] = call()
        except BaseException as exc:      # noqa: BLE001 - handed to the test
            box["error"] = exc
    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), "the read blocked"
    if "error" in box:
        raise box["error"]
    return box.get("value")


@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "directory", "oversized"])
def test_run_directory_files_are_read_only_when_they_are_regular_files_below_a_cap(tmp_path, kind):
    path = tmp_path / "config.json"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "dev-zero":
        path.symlink_to("/dev/zero")
    elif kind == "directory":
        path.mkdir()
    else:
        path.write_bytes(b" " * (files.JSON_MAX + 1))
    with pytest.raises(InputError, match="config.json: (a FIFO|a device|a directory|.* bytes, more than)"):
        _with_timeout(lambda: read_run_record(tmp_path))
    (tmp_path / "curve.csv").symlink_to("/dev/zero")
    with pytest.raises(InputError, match="curve.csv: a device"):
        _with_timeout(lambda: RunDirectory(tmp_path).read_curve())


@pytest.mark.slow     # subprocesses of the CLI (a few seconds each): part of make test
def test_a_fifo_run_record_is_one_error_line_not_a_hang(tmp_path):
    os.mkfifo(tmp_path / "config.json")
    done = cli("evaluate", "--agent", str(tmp_path), "--testcase", "steady-state", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "config.json: a FIFO" in done.stderr, done.stderr


@pytest.mark.parametrize("text", ["step,reward\nabc,def\n", "\x00\x01garbage\xff", "a,b\n1,2\n"])
def test_a_damaged_learning_curve_is_an_input_error(tmp_path, text):
    (tmp_path / "curve.csv").write_bytes(text.encode("latin-1"))
    with pytest.raises(InputError, match="curve.csv: not a learning curve"):
        RunDirectory(tmp_path).read_curve()


# 2 and 17. seeds and numbers ---------------------------------------------------------------------

def test_the_longest_seed_list_allowed_parses_without_a_hang():
    seeds = _with_timeout(lambda: schema.parse_seeds("0-999999"), seconds=20)
    assert len(seeds) == schema.MAX_SEEDS and seeds[:2] == [0, 1] and seeds[-1] == 999_999
    assert schema.parse_seeds("5-7,0,6,1-2") == [5, 6, 7, 0, 1, 2]
    with pytest.raises(InputError, match="at most"):
        schema.parse_seeds("0-999999,1000000")


@pytest.mark.parametrize("text", ["１２", "1_0", "٣", "-1", "1-2-3", "0x10", "+1"])
def test_seeds_are_ascii_digits_only(text):
    with pytest.raises(InputError, match="ASCII digits"):
        schema.parse_seeds(text)


@pytest.mark.parametrize("value", ["３２", "1_0", "nan", "inf", "0x20", ""])
def test_hyperparameters_given_as_text_are_ascii_decimal_numbers(value):
    with pytest.raises(InputError, match="batch_size"):
        schema.validate({"batch_size": value}, "sec-ddpg")
    assert schema.validate({"batch_size": "32", "learning_rate": "1e-3"}, "sec-ddpg")["batch_size"] == 32


def test_set_option_refuses_full_width_digits(tmp_path, capsys):
    assert main(["train", "--steps", "100", "--set", "batch_size=３２", "--out", str(tmp_path / "run")]) == 2
    assert "batch_size" in one_error_line(capsys)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("source", ["study:x#", "study:x#0", "study:x#３"])
def test_a_study_source_needs_an_ascii_k_of_at_least_one(tmp_path, capsys, source):
    code = main(["sweep", "run", "--config", source, "--seeds", "0", "--steps", "100", "--name", "s",
                 "--storage", url_of(tmp_path)])
    assert code == 2 and "#K with K >= 1" in one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text", ["a: 1\nb: 2\na: 3\n", "a: {x: 1, x: 2}\n", "- {k: 1}\n- {k: 1, k: 2}\n"])
def test_a_duplicate_yaml_key_is_refused(tmp_path, text):
    (tmp_path / "f.yaml").write_text(text)
    with pytest.raises(InputError, match="duplicate key"):
        read_yaml(tmp_path / "f.yaml")


def test_yaml_merge_keys_and_equal_values_under_other_keys_still_read(tmp_path):
    (tmp_path / "f.yaml").write_text("a: {x: 1}\nb: {x: 1}\nc:\n  <<: {y: 2}\n  z: 3\n")
    assert read_yaml(tmp_path / "f.yaml") == {"a": {"x": 1}, "b": {"x": 1}, "c": {"y": 2, "z": 3}}


# 3. the SQLite WAL -------------------------------------------------------------------------------

def _trials_in_a_copy_of_the_db_alone(tmp_path, name):
    copy = tmp_path / f"copy-{name}"
    copy.mkdir()
    shutil.copy(tmp_path / "studies.db", copy / "studies.db")      # the .db file only, as a backup would
    with sqlite3.connect(copy / "studies.db") as connection:
        return connection.execute("SELECT COUNT(*) FROM trials t JOIN studies s ON t.study_id = s.study_id "
                                  "WHERE s.study_name = ? AND t.state = 'COMPLETE'", (name,)).fetchone()[0]


@pytest.mark.slow
def test_a_copy_of_the_db_file_alone_holds_every_trial_after_launch_and_after_a_killed_launch_resumed(tmp_path):
    pi_study(tmp_path / "pi.yaml", trials=4, workers=1)
    done = cli("study", "launch", "pi.yaml", "--storage", url_of(tmp_path), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "A new study created" not in done.stderr     # optuna's INFO line stays out of the command's output
    assert _trials_in_a_copy_of_the_db_alone(tmp_path, "pi") == 4
    assert not (tmp_path / "studies.db-wal").exists() or (tmp_path / "studies.db-wal").stat().st_size == 0

    # killed: the next command (resume) checkpoints what both wrote
    pi_study(tmp_path / "long.yaml", trials=8, workers=1, episodes=4, episode_steps=500)
    launcher = subprocess.Popen([sys.executable, "-m", "hpo.cli", "study", "launch", "long.yaml", "--storage",
                                 url_of(tmp_path)], cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(REPO)},
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + LIMIT_S
    study_has = lambda: storage.study_exists(url_of(tmp_path), "long") and any(   # noqa: E731
        t.state.is_finished() for t in optuna.load_study(study_name="long", storage=url_of(tmp_path)).trials)
    while not study_has() and time.monotonic() < deadline:
        time.sleep(0.2)
    os.killpg(launcher.pid, 9)
    launcher.wait(timeout=10)
    time.sleep(6)          # the killed trial's lease runs out (grace_s 5)
    done = cli("study", "resume", "long", "--storage", url_of(tmp_path), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert _trials_in_a_copy_of_the_db_alone(tmp_path, "long") == 8


# 4. forged cells ---------------------------------------------------------------------------------

def _stored_cell(tmp_path, seed=3):
    spec = schema.RunSpec(steps=300)
    cell = Cell("tiny", "sec-ddpg", seed, cell_key(spec, seed), spec)
    run_dir = tmp_path / "cell"
    run_dir.mkdir()
    result = {"cell": cell.attrs(), "metrics": {"hpo": {"mean_reward": -0.5}}, "run_dir": str(run_dir),
              "train_s": 1.0, "eval_s": 1.0, "steps_per_s": 100.0, "git_revision": "x"}
    result["checksum"] = result_checksum(result)
    (run_dir / "cell.json").write_text(json.dumps(result))
    (run_dir / COMPLETE_MARKER).write_text("")
    return cell, run_dir, result


def test_an_untouched_cell_result_is_read(tmp_path):
    cell, run_dir, result = _stored_cell(tmp_path)
    assert read_cell(run_dir, cell) == result


@pytest.mark.parametrize("forge", ["value", "seed", "key", "no-checksum"])
def test_an_edited_cell_result_is_not_trusted(tmp_path, forge):
    cell, run_dir, result = _stored_cell(tmp_path)
    if forge == "value":
        result["metrics"]["hpo"]["mean_reward"] = 999.0
    elif forge == "seed":
        result["cell"]["seed"] = 4
    elif forge == "key":
        result["cell"]["key"] = "0" * 20
    else:
        del result["checksum"]
    (run_dir / "cell.json").write_text(json.dumps(result))
    with pytest.raises(InputError, match="not trusted"):
        read_cell(run_dir, cell)
    assert (run_dir / "cell.json").is_file()      # left for a look


# 8 and 9. --root, labels, and a sweep in which nothing succeeded ---------------------------------

@pytest.mark.parametrize("root", ["/dev/null/x", "/sys/kernel/x", "/proc/x", "file"])
def test_sweep_root_must_be_a_folder_the_sweep_can_write(tmp_path, capsys, root):
    (tmp_path / "file").write_text("")
    root = str(tmp_path / root) if root == "file" else root
    code = main(["sweep", "run", "--seeds", "0", "--steps", "100", "--name", "s", "--root", root,
                 "--storage", url_of(tmp_path)])
    assert code == 2 and "--root" in one_error_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_run_file_labels_are_folder_names():
    assert file_label("/x/...yaml") == "run"
    assert file_label("a/..b.yaml") == "b"
    assert file_label("my run (2).yaml") == "my_run_2_"


def test_a_cell_label_from_the_database_cannot_leave_the_root(tmp_path):
    spec = schema.RunSpec(steps=300)
    problem = SweepProblem(algo="ddpg", steps=300, methods=("sec-ddpg",), seeds=(0,), variants=(),
                           test_cases=("steady-state",), root=str(tmp_path), source="x", benchmark="grid")
    for label in ("..", "a/../../b", "."):
        with pytest.raises(InputError, match="not a folder name"):
            problem.run_dir(Cell(label, "sec-ddpg", 0, cell_key(spec, 0), spec))


def test_a_sweep_command_in_which_every_cell_failed_exits_non_zero(capsys):
    from hpo.cli.running import run_guarded
    failed = SweepStatus("s", "grid", "paper", 100, {"sec-ddpg": {"done": 0, "failed": 2}}, None, None, [])
    assert run_guarded(lambda: failed, "s", None, kind="sweep", work="cells") == 1
    assert "every cell failed" in capsys.readouterr().err
    some = SweepStatus("s", "grid", "paper", 100, {"sec-ddpg": {"done": 1, "failed": 1}}, None, None, [])
    assert run_guarded(lambda: some, "s", None, kind="sweep", work="cells") == 0


# 10 and 11. a study keeps its problem; empty sections --------------------------------------------

def test_resume_force_refuses_a_change_of_method_or_benchmark(tmp_path, capsys):
    path = pi_study(tmp_path / "pi.yaml", trials=2, workers=1)
    assert main(["study", "launch", str(path), "--create-only", "--storage", url_of(tmp_path)]) == 0
    capsys.readouterr()
    changed = tmp_path / "agent.yaml"
    changed.write_text(yaml.safe_dump({"benchmark": "grid", "method": "sec-ddpg", "trials": 2, "budget_steps": 100,
                                       "search": "all"}))
    assert main(["study", "resume", "pi", "--definition", str(changed), "--force", "--storage",
                 url_of(tmp_path)]) == 2
    assert "a study keeps its method" in one_error_line(capsys)
    study = optuna.load_study(study_name="pi", storage=url_of(tmp_path))
    assert all(t.state == optuna.trial.TrialState.WAITING for t in study.trials)


@pytest.mark.parametrize("section", ["objective", "sampler", "pruner", "lease"])
@pytest.mark.parametrize("empty", [[], ""])
def test_an_empty_section_is_refused_not_taken_for_the_defaults(tmp_path, capsys, section, empty):
    definition = yaml.safe_load(pi_study(tmp_path / "pi.yaml").read_text())
    definition[section] = empty
    (tmp_path / "pi.yaml").write_text(yaml.safe_dump(definition))
    assert main(["study", "launch", str(tmp_path / "pi.yaml"), "--storage", url_of(tmp_path)]) == 2
    assert f"{section}: " in one_error_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pi.yaml"]


# 12. closed pipes, full disks --------------------------------------------------------------------

@pytest.fixture
def a_study_db(tmp_path):
    """A PI study (created, trials queued) and a sweep (created, cells queued)."""
    from hpo.sweeps import engine as sweep_engine
    path = pi_study(tmp_path / "pi.yaml", trials=2, workers=1)
    assert main(["study", "launch", str(path), "--create-only", "--storage", url_of(tmp_path)]) == 0
    sweep_engine.run(seeds="0-3", steps=100, name="s", storage_url=url_of(tmp_path), root=tmp_path / "runs",
                     create_only=True)
    return url_of(tmp_path)


@pytest.mark.slow     # subprocesses of the CLI (a few seconds each): part of make test
@pytest.mark.parametrize("args", [["study", "list"], ["study", "status", "pi"], ["study", "trials", "pi"],
                                  ["sweep", "status", "s", "--json"]])
def test_a_closed_pipe_ends_the_command_quietly(tmp_path, a_study_db, args):
    reader = subprocess.Popen([sys.executable, "-m", "hpo.cli", *args, "--storage", a_study_db], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ,
                                                                                   "PYTHONPATH": str(REPO)})
    reader.stdout.close()          # `| head` that has read its lines
    _, err = reader.communicate(timeout=LIMIT_S)
    assert reader.returncode in (0, 141) and err == b"", err.decode()


@pytest.mark.slow     # subprocesses of the CLI (a few seconds each): part of make test
@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="a system without /dev/full")
def test_a_full_disk_is_one_error_line(tmp_path, a_study_db):
    with open("/dev/full", "w") as full:
        done = subprocess.run([sys.executable, "-m", "hpo.cli", "sweep", "status", "s", "--json", "--storage",
                               a_study_db], cwd=tmp_path, stdout=full, stderr=subprocess.PIPE, text=True,
                              timeout=LIMIT_S, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 1
    assert done.stderr == "sec-hpo: error: cannot write the output: No space left on device\n"


# 18. the help text ---------------------------------------------------------------------------------

def _parsers(parser):
    yield parser
    for action in parser._actions:
        for sub in getattr(action, "choices", None).values() if isinstance(action.choices, dict) else ():
            yield from _parsers(sub)


def test_no_help_text_says_default_none_or_says_its_default_twice():
    for parser in _parsers(build_parser()):
        text = " ".join(parser.format_help().split())
        assert "(default: None)" not in text, parser.prog
        assert not re.search(r"\(default: [^)]*\) \(default:", text), parser.prog


def test_a_sweep_of_the_paper_configuration_without_methods_sweeps_both(tmp_path):
    # it once stored a sweep of 0 cells (the paper source had no configuration for the default
    # methods), which every later command then refused to read
    from hpo.sweeps import engine as sweep_engine
    created = sweep_engine.run(seeds="0-1", steps=100, name="p", storage_url=url_of(tmp_path), root=tmp_path / "r",
                               create_only=True)
    assert {method: counts["pending"] for method, counts in created.counts.items()} == {"sec-ddpg": 2, "ddpg": 2}


# 13. upper bounds ----------------------------------------------------------------------------------

@pytest.mark.parametrize("args, words", [
    (["--steps", "100000000000000"], "steps = 100000000000000 must be an integer in [1, 1e+09]"),
    (["--steps", "900000000"], "the replay buffer would take"),
    (["--threads", "100000"], "--threads = 100000 must be an integer in [1, 1024]"),
    (["--engine", "batched", "--seeds", "0-5000", "--steps", "100"], "5001 seeds: a batch trains at most 4096"),
    (["--engine", "batched", "--seeds", "0-99", "--steps", "300000000"], "x 100 agents"),
])
def test_train_refuses_what_no_machine_can_hold_before_writing(tmp_path, capsys, args, words):
    out = tmp_path / "run"
    assert _with_timeout(lambda: main(["train", *args, "--out", str(out), "--no-progress"]), seconds=30) == 2
    assert words in one_error_line(capsys)
    assert not out.exists()


# 5. orphaned workers -------------------------------------------------------------------------------

def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_workers_stop_when_sweep_run_is_killed_and_status_says_their_cells_are_stale(tmp_path):
    run_file = sweep_run_file(tmp_path, episode_steps=150)
    run_file.write_text(run_file.read_text().replace("steps: 300", "steps: 3000"))
    launcher = subprocess.Popen([sys.executable, "-m", "hpo.cli", "sweep", "run", "--config", str(run_file),
                                 "--seeds", "0-9", "--workers", "2", "--name", "o", "--root", str(tmp_path / "runs"),
                                 "--storage", url_of(tmp_path), "--no-progress"], cwd=tmp_path,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env={**os.environ, "PYTHONPATH": str(REPO)})
    deadline = time.monotonic() + 120
    pids = set()
    while len(pids) < 2 and time.monotonic() < deadline:
        time.sleep(0.3)
        pids = {t.user_attrs["pid"] for t in running_trials(url_of(tmp_path), "o") if "pid" in t.user_attrs}
    assert len(pids) == 2, "both workers running a cell"
    launcher.kill()            # SIGKILL of the parent alone: its workers are left behind
    launcher.wait(timeout=10)
    deadline = time.monotonic() + 90
    while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.3)
    assert not any(_alive(pid) for pid in pids), "the orphaned workers went on"
    done = cli("sweep", "status", "o", "--storage", url_of(tmp_path), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "running:" not in done.stdout and "ETA" not in done.stdout, done.stdout


def test_paper_trials_is_refused_for_a_scale_that_tunes_nothing(tmp_path, capsys):
    assert main(["paper", "--scale", "small", "--trials", "3", "--out", str(tmp_path / "out")]) == 2
    assert "tunes nothing" in one_error_line(capsys)
    assert not (tmp_path / "out").exists()


# 7. damaged journals -------------------------------------------------------------------------------

def _damage(path, kind):
    lines = path.read_bytes().splitlines(keepends=True)
    if kind == "bad line":
        lines[1] = b"{not json\n"
    elif kind == "random bytes":
        lines.append(b"\xff\xfe\x00garbage\n")
    elif kind == "unknown op code":
        record = json.loads(lines[1])
        record["op_code"] = 99
        lines[1] = (json.dumps(record) + "\n").encode()
    else:                                   # a write cut off
        lines[-1] = lines[-1][:len(lines[-1]) // 2]
    path.write_bytes(b"".join(lines))


@pytest.mark.parametrize("kind, words", [("bad line", "line 2 is not JSON"), ("random bytes", "is not UTF-8"),
                                         ("unknown op code", "op_code 99"), ("cut off", "was cut off")])
def test_a_damaged_journal_is_one_error_line_and_is_not_written(tmp_path, capsys, kind, words):
    path = tmp_path / "j.log"
    url = f"journal:///{path}"
    study = storage.create_study(storage.open_storage(url, create=True), "pi")
    study.tell(study.ask(), 1.0)
    _damage(path, kind)
    damaged = path.read_bytes()
    for args in (["study", "list"], ["study", "resume", "pi"]):
        assert main([*args, "--storage", url]) == 2
        assert words in one_error_line(capsys)
    assert path.read_bytes() == damaged


def test_study_list_keeps_sweeps_apart(tmp_path, a_study_db, capsys):
    assert main(["study", "list", "--storage", a_study_db]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("pi  grid pi") and lines[1:] == ["and 1 sweep (s): see `sec-hpo sweep list`"]
