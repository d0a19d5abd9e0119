"""The one module that opens and queries study storage: studies, sweeps and reports go through it
(nothing else touches optuna's storage objects or their private parts).

The storage URL is the only thing that changes between a laptop and a cluster. The default is
the environment variable SEC_HPO_STORAGE if set, else an SQLite file in the working directory;
`postgresql://user@host/db` works unchanged (driver: psycopg 3). `journal:///study.log`
(relative) or `journal:////abs/study.log` is optuna's journal file, for one machine only:
- it keeps no heartbeats (optuna's heartbeat and fail_stale_trials need an RDB storage), so
  hpo.execution.lease reaps a trial only when its holder was a process on this machine that is gone (or
  it recorded no holder and started more than the grace period ago); a trial held on another
  machine stays RUNNING for ever;
- every process replays the whole log when it opens the study (slower as the log grows);
- writers serialise on a lock file beside it; the lock of a writer killed while it wrote is
  broken after 30 s (optuna's JournalFileSymlinkLock grace period);
- a crash of the machine in the middle of a write can leave a torn last line, which optuna
  refuses to read past.

SQLite is put in WAL mode (readers never block the writer; the mode is stored in the file) and
every connection waits up to `BUSY_TIMEOUT_S` for a lock and syncs at WAL checkpoints only
(synchronous=NORMAL: a crash of the machine may lose the last commits, never consistency; a
killed process loses nothing). A call that still meets "database is locked" (SQLite can refuse
without waiting, e.g. when two writers race on a read-then-write transaction) is retried with
jittered exponential backoff.
"""
from __future__ import annotations

import contextlib
import functools
import json
import sqlite3
import warnings
from pathlib import Path
from typing import Any, Sequence

import optuna
import optuna.storages.journal
import sqlalchemy.event
import sqlalchemy.exc
from optuna.storages import BaseStorage
from optuna.storages._heartbeat import BaseHeartbeat
from optuna.storages.journal._storage import JournalOperation  # the op codes a journal line may hold
from optuna.trial import FrozenTrial, TrialState
from sqlalchemy.engine import make_url

from envs.errors import InputError
from hpo.execution.sqlite import (
    BUSY_TIMEOUT_S,
    RetryingRDBStorage,
    begin_immediate,
    connect_read_only,
    enable_wal,
    is_locked_error,
    is_schema_race,
    retry_locked,
    sqlite_pragmas,
)

# the URL checks are part of this module's interface: callers ask storage for all of it
from hpo.execution.urls import check_study_name, check_writable, database_file, display_url, resolve_url  # noqa: F401


class JournalFileStorage(optuna.storages.JournalStorage):
    """optuna's journal storage on one local file, with its URL (for messages, like RDBStorage.url)."""

    def __init__(self, path: Path) -> None:
        super().__init__(optuna.storages.journal.JournalFileBackend(str(path)))
        self.url = f"journal:///{path}"


def check_journal(path: Path) -> None:
    """InputError naming the line when the journal file `path` is damaged: a line that is not
    UTF-8 JSON of a known operation, or a last line cut off (a write that was killed; optuna
    would append the next record to it). Checked before optuna reads or appends anything."""
    known = {op.value for op in JournalOperation}
    where = f"--storage: {path}"
    with open(path, "rb") as journal:
        number, line = 0, b""
        for number, line in enumerate(journal, 1):
            try:
                record = json.loads(line.decode("utf-8"))
            except UnicodeDecodeError as exc:
                raise InputError(f"{where}: line {number} is not UTF-8 (byte {exc.start}): a damaged journal; "
                                 "restore it from a copy") from None
            except json.JSONDecodeError as exc:
                cut = not line.endswith(b"\n")
                raise InputError(f"{where}: line {number} " + ("was cut off (a killed write); remove that last line "
                                 "or restore a copy" if cut else f"is not JSON ({exc.msg}): a damaged journal; "
                                 "restore it from a copy")) from None
            if not isinstance(record, dict) or record.get("op_code") not in known:
                code = record.get("op_code") if isinstance(record, dict) else None
                raise InputError(f"{where}: line {number} is not a journal operation (op_code {code!r}): a damaged "
                                 "journal; restore it from a copy")
        if number and not line.endswith(b"\n"):
            raise InputError(f"{where}: line {number} was cut off (a killed write); remove that last line or "
                             "restore a copy")


def open_storage(url: str | None = None, *, create: bool = False, heartbeat_s: int | None = None,
                 grace_s: int | None = None, read_only: bool = False) -> RetryingRDBStorage | JournalFileStorage:
    """Open the storage at `url` (None = the default SQLite file in the working directory).

    `create=False` refuses a missing SQLite or journal file instead of making an empty one.
    `heartbeat_s` and `grace_s` set optuna's trial heartbeat (hpo.execution.lease.LeasePolicy.storage_options;
    a journal has none). `read_only=True` (status, list, trials, export, best) opens an SQLite
    file without writing to it, so it works on a read-only file or mount (a journal file must be
    writable: optuna opens it for appending).
    """
    url = resolve_url(url)
    path = database_file(url)
    if path is not None:
        if not create and not path.exists():
            raise InputError(f"--storage: no study database at {path}")
        if path.exists() and not path.is_file():
            raise InputError(f"--storage: {path} is not a file")
    if make_url(url).get_backend_name() == "journal":
        check_writable(url)
        if path.exists():
            check_journal(path)
        return JournalFileStorage(path)
    engine_kwargs: dict[str, Any] = {}
    if path is not None:
        if read_only:
            engine_kwargs["creator"] = functools.partial(connect_read_only, path)
        else:
            check_writable(url)
            try:
                retry_locked(enable_wal, path)
            except sqlite3.DatabaseError as exc:
                raise InputError(f"--storage: {path} is not a usable SQLite database ({exc})") from None
            engine_kwargs["connect_args"] = {"timeout": BUSY_TIMEOUT_S}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            # making the tables is idempotent, so losing a race with another process is retried
            opened = retry_locked(RetryingRDBStorage, url, engine_kwargs=engine_kwargs,
                                  heartbeat_interval=heartbeat_s, grace_period=grace_s,
                                  retry_if=lambda exc: is_locked_error(exc) or is_schema_race(exc))
        except (sqlalchemy.exc.DatabaseError, optuna.exceptions.StorageInternalError) as exc:
            raise InputError(f"--storage: cannot open {make_url(url).render_as_string()}: "
                             f"{str(exc.__cause__ or exc).splitlines()[0]}") from None
    if path is not None and not read_only:
        # optuna made the engine: attach the pragmas, then drop the connections it opened without them
        sqlalchemy.event.listen(opened.engine, "connect", sqlite_pragmas)
        sqlalchemy.event.listen(opened.engine, "begin", begin_immediate)
        opened.engine.dispose()
    return opened


def study_names(storage: BaseStorage) -> list[str]:
    return optuna.get_all_study_names(storage)


def create_study(storage: BaseStorage, name: str, directions: Sequence[str] = ("maximize",)) -> optuna.Study:
    """A new study with one direction per objective (default: maximise the mean reward); refuses a
    name that exists."""
    if name in study_names(storage):
        raise InputError(f"study {name!r} already exists in {_where(storage)}; continue it with "
                         f"`sec-hpo study resume {name}` or pick another --name")
    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(max(verbosity, optuna.logging.WARNING))   # no "[I ...] A new study created"
    try:
        return optuna.create_study(storage=storage, study_name=name, directions=list(directions))
    except optuna.exceptions.DuplicatedStudyError:
        # another process created it between the check above and here
        raise InputError(f"study {name!r} already exists in {_where(storage)} (created by another process "
                         "just now); pick another --name") from None
    finally:
        optuna.logging.set_verbosity(verbosity)


def load_study(storage: BaseStorage, name: str, *, sampler: optuna.samplers.BaseSampler | None = None,
               pruner: optuna.pruners.BasePruner | None = None) -> optuna.Study:
    names = study_names(storage)
    if name not in names:
        known = ", ".join(names) if names else "none"
        raise InputError(f"no study named {name!r} in {_where(storage)} (studies there: {known})")
    return optuna.load_study(study_name=name, storage=storage, sampler=sampler, pruner=pruner)


def copy_studies(source_url: str, destination_url: str, names: Sequence[str] = ()) -> dict[str, int]:
    """Copy studies (`names`, default all) from one storage to another; returns {name: trials copied}.

    optuna.copy_study keeps the direction, the study's user and system attrs and every trial in
    order (so with its number): state, values, params and distributions, intermediate values, user
    and system attrs, start and end times. Heartbeats are not copied (a RUNNING trial arrives
    without one; its lease then decides from its holder). Every name is checked, against both
    storages, before anything is copied: a study missing from the source, or one the destination
    already has, is refused.
    """
    source = open_storage(source_url)
    available = study_names(source)
    names = list(dict.fromkeys(names)) or available
    if not names:
        raise InputError(f"no studies in {_where(source)}")
    missing = [name for name in names if name not in available]
    if missing:
        raise InputError(f"--study: no study named {missing[0]!r} in {_where(source)} "
                         f"(studies there: {', '.join(available) or 'none'})")
    destination = open_storage(destination_url, create=True)
    taken = [name for name in names if name in study_names(destination)]
    if taken:
        raise InputError(f"study {taken[0]!r} already exists in {_where(destination)}; nothing was copied "
                         "(copy the others with --study, or delete it there first)")
    copied = {}
    for name in names:
        optuna.copy_study(from_study_name=name, from_storage=source, to_storage=destination)
        copied[name] = len(source.get_all_trials(source.get_study_id_from_name(name), deepcopy=False))
    return copied


def _where(storage: BaseStorage) -> str:
    url = getattr(storage, "url", None)
    return make_url(url).render_as_string() if url else "the storage"


def database_exists(url: str) -> bool:
    """False only for an SQLite or journal file that does not exist yet (a server database always exists)."""
    path = database_file(resolve_url(url))
    return path is None or path.exists()


def study_exists(url: str, name: str) -> bool:
    """Whether `url` holds a study `name`; False for a missing SQLite file or one without tables yet
    (another process is creating it). Reads only."""
    url = resolve_url(url)
    path = database_file(url)
    if path is not None and not path.exists():
        return False
    if path is None or make_url(url).get_backend_name() != "sqlite":
        return name in study_names(open_storage(url))
    try:
        with contextlib.closing(connect_read_only(path)) as connection:
            tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if "studies" not in tables:
                return False
            return connection.execute("SELECT 1 FROM studies WHERE study_name = ?", (name,)).fetchone() is not None
    except sqlite3.DatabaseError as exc:
        raise InputError(f"--storage: {path} is not a usable SQLite database ({exc})") from None


# --- trials: what hpo.execution.lease and hpo.execution.workers need below optuna's public Study API ---

def record_heartbeat(study: optuna.Study, trial: optuna.Trial) -> None:
    # a journal keeps no heartbeats (module docstring)
    if isinstance(study._storage, BaseHeartbeat):
        study._storage.record_heartbeat(trial._trial_id)


def expired_trials(study: optuna.Study) -> set[int]:
    """Numbers of the RUNNING trials whose heartbeat is older than the storage's grace period."""
    opened = study._storage
    if not isinstance(opened, BaseHeartbeat) or not opened.get_heartbeat_interval():
        return set()
    # optuna answers this query only at the storage level (its own stale-trial reaper uses it)
    return {opened.get_trial_number_from_id(trial_id) for trial_id in opened._get_stale_trial_ids(study._study_id)}


def frozen_trial(study: optuna.Study, trial: optuna.Trial | FrozenTrial) -> FrozenTrial:
    return study._storage.get_trial(trial._trial_id)


def fail_trial(study: optuna.Study, trial: optuna.Trial | FrozenTrial, attrs: dict[str, Any]) -> bool:
    """Set `attrs` on a RUNNING trial and fail it; False if another process finished it first."""
    try:
        for key, value in attrs.items():
            study._storage.set_trial_user_attr(trial._trial_id, key, value)
        return study._storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL)
    except optuna.exceptions.UpdateFinishedTrialError:
        return False


def claim_waiting_trial(study: optuna.Study, trial: FrozenTrial) -> optuna.Trial | None:
    """Take the queued `trial` as Study.ask takes the next queued one (WAITING -> RUNNING, which the
    storage refuses where another process took or finished it first); None where it did."""
    try:
        if not study._storage.set_trial_state_values(trial._trial_id, state=TrialState.RUNNING):
            return None
    except optuna.exceptions.UpdateFinishedTrialError:
        return None
    return optuna.trial.Trial(study, trial._trial_id)


def add_trial(study: optuna.Study, template: FrozenTrial) -> int:
    """Add `template` (e.g. a WAITING retry) to the study; returns its number (Study.add_trial does not)."""
    trial_id = study._storage.create_new_trial(study._study_id, template_trial=template)
    return study._storage.get_trial_number_from_id(trial_id)
