"""Atomic file writes: write beside the target, then rename over it, so that a reader (or a
kill -9 in the middle) sees the old file or the new one, never a torn one."""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

from envs.errors import InputError


@contextlib.contextmanager
def write_atomic(path: str | Path, option: str = "output") -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it replaces `path`, on error it is removed.

    An OSError of the write (read-only mount, full disk, permission) becomes an InputError naming
    `option` and the file.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:
        raise InputError(f"{option}: cannot write {path} ({exc.strerror or exc})") from None
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


def check_output_file(option: str, path: str | Path, suffixes: tuple[str, ...] | None = None) -> Path:
    """`path` as a file the command can write at its end, checked before any work: InputError for
    a directory, a missing or non-directory parent, or (where `suffixes` is given) another suffix.
    A read-only location shows when the file is first opened (`write_atomic`), which callers do
    before the run."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{option}: {path} is a directory; give a file name")
    if not path.parent.is_dir():
        what = "is not a directory" if path.parent.exists() else "does not exist"
        raise InputError(f"{option}: {path}: directory {path.parent} {what}")
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise InputError(f"{option}: {path}: expected a {' or '.join(suffixes)} file")
    return path


SYSTEM_DIRS = (Path("/proc"), Path("/sys"), Path("/dev"))


def check_output_dir(option: str, path: str | Path) -> Path:
    """`path` (resolved) as a folder the command can make or write into, checked before any work:
    InputError for an existing non-directory, a folder under /proc, /sys or /dev, or a nearest
    existing ancestor that is not a writable directory (`--root /dev/null/x`)."""
    path = Path(path).expanduser().resolve()
    if any(path == top or top in path.parents for top in SYSTEM_DIRS):
        raise InputError(f"{option} {path}: a system folder; give a folder for results")
    if path.exists() and not path.is_dir():
        raise InputError(f"{option} {path}: exists and is not a directory")
    ancestor = path
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"{option} {path}: {ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"{option} {path}: {ancestor} is not writable")
    return path
