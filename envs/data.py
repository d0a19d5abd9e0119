"""Data files shipped with the package (envs/data/*.csv; copies of the shared data, see tests)."""
from __future__ import annotations

from pathlib import Path


def package_data(name: str) -> Path:
    """Path of the shipped file `name`."""
    return Path(__file__).resolve().parent / "data" / name
