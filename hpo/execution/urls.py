"""Storage URLs and names: the default URL, making a URL absolute (so workers and later commands
open the same file), checking its driver, its file and whether it can be written, and study names
that are safe as file names. Pure checks: nothing here opens a database (hpo.execution.storage does)."""
from __future__ import annotations

import os
from pathlib import Path

import sqlalchemy.exc
from sqlalchemy.engine import URL, make_url

from envs.errors import InputError

DEFAULT_FILE = "sec_hpo.db"
URL_ENV = "SEC_HPO_STORAGE"       # the default storage URL of every command that takes --storage
SUPPORTED_DIALECTS = ("sqlite", "postgresql", "mysql", "journal")
FILE_SCHEMES = ("sqlite", "journal")       # storages in one local file
# the pip package of each SQLAlchemy driver, named when the driver is missing
DRIVER_PACKAGES = {"psycopg2": "psycopg2-binary", "psycopg": "psycopg[binary]", "pg8000": "pg8000",
                   "mysqldb": "mysqlclient", "pymysql": "PyMySQL"}


def default_url() -> str:
    return f"sqlite:///{Path.cwd() / DEFAULT_FILE}"


def resolve_url(url: str | None) -> str:
    """The absolute form of a storage URL (None = $SEC_HPO_STORAGE, else the default file in the
    working directory).

    A relative SQLite or journal path is anchored at the working directory, so worker processes
    and a later `resume` from elsewhere open the same file.
    """
    if url is None:
        url = os.environ.get(URL_ENV) or None
    if url is None:
        return default_url()
    try:
        parsed = make_url(url)
    except sqlalchemy.exc.ArgumentError:
        raise InputError(f"--storage: {url!r} is not a database URL (e.g. sqlite:///study.db, "
                         "postgresql://user@host/db)") from None
    if parsed.get_backend_name() not in SUPPORTED_DIALECTS:
        raise InputError(f"--storage: unsupported database {parsed.get_backend_name()!r}; "
                         f"choose one of {', '.join(SUPPORTED_DIALECTS)}")
    if parsed.get_backend_name() not in FILE_SCHEMES:
        _check_driver(parsed)
        return url
    if not parsed.database or parsed.database == ":memory:":
        raise InputError(f"--storage: an in-memory {parsed.get_backend_name()} storage cannot be shared by worker "
                         f"processes; give a file, e.g. {parsed.get_backend_name()}:///study.db")
    return parsed.set(database=str(Path(parsed.database).expanduser().absolute())).render_as_string(
        hide_password=False)


def _check_driver(parsed: URL) -> None:
    """InputError naming the pip package when the URL's database driver cannot be imported."""
    try:
        parsed.get_dialect().import_dbapi()
    except sqlalchemy.exc.NoSuchModuleError:
        raise InputError(f"--storage: unknown driver {parsed.drivername!r}; e.g. postgresql:// or "
                         "postgresql+psycopg://") from None
    except ImportError:
        driver = parsed.get_driver_name()
        raise InputError(f"--storage: {parsed.get_backend_name()} needs the Python driver {driver}, which is not "
                         f"installed (pip install {DRIVER_PACKAGES.get(driver, driver)})") from None


def database_file(url: str) -> Path | None:
    """The file of an SQLite or journal URL; None for server databases."""
    parsed = make_url(url)
    return Path(parsed.database) if parsed.get_backend_name() in FILE_SCHEMES else None


def check_writable(url: str) -> None:
    """Raise InputError unless the SQLite or journal file of `url` can be created or written;
    creates nothing."""
    path = database_file(url)
    if path is None:
        return
    if path.exists():
        if not path.is_file() or not os.access(path, os.R_OK | os.W_OK):
            raise InputError(f"--storage: {path} is not a writable file")
        return
    parent = path.parent
    if not parent.is_dir():
        problem = "is not a directory" if parent.exists() else "does not exist"
        raise InputError(f"--storage: {parent} {problem}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"--storage: directory {parent} is not writable")


def display_url(url: str) -> str:
    """`url` without its password, for messages."""
    return make_url(url).render_as_string()


NAME_MAX = 200


def check_study_name(name: str) -> str:
    """A study or sweep name: printable, no path separators (names become file names in exports)."""
    if not name or not name.strip():
        raise InputError("--name must not be empty")
    if len(name) > NAME_MAX:
        raise InputError(f"--name: at most {NAME_MAX} characters, got {len(name)}")
    bad = [c for c in name if c in "/\\" or not c.isprintable()]
    if bad or name in (".", ".."):
        raise InputError(f"--name {name[:60]!r}: no path separators, '..' or control characters")
    return name
