"""Files read from run and cell directories, opened only when they are what the tool wrote: a
regular file (not a FIFO, a device such as /dev/zero, or a directory; a symbolic link counts as
what it points to) below a size cap. A special file in a run directory would otherwise block a
reader forever (a FIFO) or fill memory (/dev/zero)."""
from __future__ import annotations

import os
import stat
from pathlib import Path

from envs.errors import InputError

MiB = 1 << 20
JSON_MAX = 64 * MiB          # config.json, status.json, cell.json, a checkpoint's state.json
TABLE_MAX = 1024 * MiB       # curve.csv, eval.csv
MODEL_MAX = 4096 * MiB       # model.zip, a checkpoint's weights
ARRAYS_MAX = 64 * 1024 * MiB  # a checkpoint's replay buffer (5e6 transitions of the paper's budget)


def check_regular(path: str | Path, max_bytes: int) -> Path:
    """`path` if it is a regular file of at most `max_bytes`; FileNotFoundError if it is missing,
    InputError naming it otherwise."""
    path = Path(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise FileNotFoundError(2, "no such file", str(path)) from None
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(info.st_mode):
        kind = ("a directory" if stat.S_ISDIR(info.st_mode) else "a FIFO" if stat.S_ISFIFO(info.st_mode)
                else "a device" if stat.S_ISCHR(info.st_mode) or stat.S_ISBLK(info.st_mode)
                else "a socket" if stat.S_ISSOCK(info.st_mode) else "not a regular file")
        raise InputError(f"{path}: {kind}, not a file the tool wrote; remove it or restore the run directory")
    if info.st_size > max_bytes:
        raise InputError(f"{path}: {info.st_size} bytes, more than the {max_bytes} a file of this kind may hold")
    return path


def read_bytes(path: str | Path, max_bytes: int) -> bytes:
    """The content of the regular file `path` (check_regular), read at most `max_bytes` + 1 bytes
    deep, so a file growing meanwhile cannot exceed the cap either."""
    path = check_regular(path, max_bytes)
    with open(path, "rb") as handle:
        data = handle.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise InputError(f"{path}: more than the {max_bytes} bytes a file of this kind may hold")
    return data
