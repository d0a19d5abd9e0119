"""SQLite as a study storage for several processes: WAL mode, a busy timeout, transactions that
take the write lock before they read, jittered retries of "database is locked", damage reported
as one line, and read-only connections that write nothing beside the file (see
hpo.execution.storage for why)."""
from __future__ import annotations

import atexit
import contextlib
import functools
import multiprocessing
import random
import sqlite3
import time
from pathlib import Path
from typing import Any, Callable, TypeVar

import optuna
import sqlalchemy.exc
from optuna.storages import BaseStorage, RDBStorage
from optuna.storages._heartbeat import BaseHeartbeat
from sqlalchemy.engine import make_url

from envs.errors import InputError

BUSY_TIMEOUT_S = 30.0
RETRY_ATTEMPTS = 10
RETRY_BASE_S = 0.02          # first backoff; doubles per attempt (jittered), about 20 s in all

T = TypeVar("T")


def is_locked_error(exc: BaseException | None) -> bool:
    """Whether `exc` (or what it wraps: optuna re-raises SQLAlchemy errors) is SQLite's lock refusal."""
    while exc is not None:
        if "database is locked" in str(exc) or "database table is locked" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def is_schema_race(exc: BaseException | None) -> bool:
    """Whether `exc` is another process creating optuna's tables at the same moment as this one."""
    while exc is not None:
        if isinstance(exc, (sqlalchemy.exc.IntegrityError, sqlite3.IntegrityError)) or "already exists" in str(exc):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def damage_of(exc: BaseException | None) -> str | None:
    """SQLite's words when `exc` (or what it wraps) says the file is damaged or not a database."""
    while exc is not None:
        if getattr(exc, "sqlite_errorname", None) in ("SQLITE_CORRUPT", "SQLITE_NOTADB"):
            return str(exc)
        exc = exc.__cause__ or exc.__context__
    return None


def retry_locked(call: Callable[..., T], *args: Any, retry_if: Callable[[BaseException], bool] = is_locked_error,
                 **kwargs: Any) -> T:
    """`call(*args, **kwargs)`, retried with jittered exponential backoff while `retry_if(error)`
    (default: the database is locked).

    Safe because a refused SQLite transaction is rolled back whole: nothing was written.
    """
    for attempt in range(RETRY_ATTEMPTS):
        try:
            return call(*args, **kwargs)
        except (sqlalchemy.exc.SQLAlchemyError, optuna.exceptions.StorageInternalError, sqlite3.Error) as exc:
            if attempt == RETRY_ATTEMPTS - 1 or not retry_if(exc):
                raise
            time.sleep(RETRY_BASE_S * 2 ** attempt * random.uniform(0.5, 1.5))
    raise AssertionError("unreachable")


class RetryingRDBStorage(RDBStorage):
    """RDBStorage whose every storage call is retried while SQLite reports 'database is locked'."""


def _retrying(method: Callable[..., T]) -> Callable[..., T]:
    @functools.wraps(method)
    def call(self, *args, **kwargs):
        try:
            return retry_locked(method, self, *args, **kwargs)
        except (sqlalchemy.exc.SQLAlchemyError, optuna.exceptions.StorageInternalError) as exc:
            # a file damaged past its header opens fine and fails at the first query that reads the damage
            damage = damage_of(exc)
            if damage is None:
                raise
            where = make_url(self.url).render_as_string()
            raise InputError(f"--storage: {where} is damaged ({damage}); restore it from a copy") from None
    return call


# every call of the storage interface optuna uses (trials, studies, heartbeats)
for _name in sorted(BaseStorage.__abstractmethods__ | BaseHeartbeat.__abstractmethods__):
    setattr(RetryingRDBStorage, _name, _retrying(getattr(RDBStorage, _name)))


CHECKPOINT_TIMEOUT_S = 2.0   # how long the checkpoint at exit waits for another process's readers
_written: set[Path] = set()  # the SQLite files this process opened for writing


def enable_wal(path: Path) -> None:
    with contextlib.closing(sqlite3.connect(path, timeout=BUSY_TIMEOUT_S)) as connection:
        connection.execute("PRAGMA journal_mode=WAL")
    if not _written:
        atexit.register(checkpoint_written)
    _written.add(Path(path).resolve())


def checkpoint(path: Path) -> bool:
    """Move the commits in `path`'s -wal file into the database file and empty the -wal file, so a
    copy of the .db file alone holds every study. True when the whole log was moved (False while
    another process reads or writes: its last exit checkpoints then)."""
    if not Path(path).is_file():
        return False
    try:
        with contextlib.closing(sqlite3.connect(path, timeout=CHECKPOINT_TIMEOUT_S)) as connection:
            busy, _, _ = connection.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
            return busy == 0
    except sqlite3.Error:
        return False


def checkpoint_written() -> None:
    """At the exit of the main process (the command, not its workers): checkpoint every SQLite
    database it wrote. Without this the data stays in X.db-wal: the connections are never closed
    one by one (SQLite's own checkpoint at the last close), and a small study never reaches the
    automatic checkpoint's 1000 pages."""
    if multiprocessing.parent_process() is not None:
        return
    for path in sorted(_written):
        checkpoint(path)


def sqlite_pragmas(connection: sqlite3.Connection, record) -> None:
    # the busy timeout comes with the connect args; this setting is per connection
    connection.execute("PRAGMA synchronous = NORMAL")
    # sqlite3 itself would BEGIN only at the first write, so a read-check-write such as optuna's
    # WAITING -> RUNNING (ask) read outside the transaction and two workers took the same
    # queued trial; _begin starts the transaction before the read instead (SQLAlchemy's recipe)
    connection.isolation_level = None


def begin_immediate(connection) -> None:
    # IMMEDIATE: the write lock is taken (waiting up to the busy timeout) before the read. A deferred
    # BEGIN fails at once at the write where another writer changed the snapshot, and optuna's
    # cached storage writes through private methods that the retry above does not wrap
    connection.exec_driver_sql("BEGIN IMMEDIATE")


def connect_read_only(path: Path) -> sqlite3.Connection:
    """A connection that writes nothing, not even SQLite's -wal/-shm files beside the database.

    A WAL database whose -wal file exists has a writer (or the commits of one that was killed)
    whose recent commits live in that file: read it through the shared memory (mode=ro). Without
    a -wal file everything is in the database file, which is read as is (immutable=1); mode=ro
    would create -wal/-shm files, and fails where the directory is read-only.
    """
    wal = path.with_name(path.name + "-wal")
    mode = "mode=ro" if wal.exists() else "immutable=1"
    return sqlite3.connect(f"file:{path}?{mode}", uri=True, timeout=BUSY_TIMEOUT_S, check_same_thread=False)
