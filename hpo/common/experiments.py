"""Where the shipped experiments (the YAML files of the top-level `studies` package) are, in a
source checkout and in an installed wheel alike (importlib.resources)."""
from __future__ import annotations

from importlib import resources
from pathlib import Path


def experiments_dir() -> Path:
    """The folder of the shipped experiments: runs/, search/, paper/."""
    return Path(str(resources.files("studies")))


def experiment_file(*parts: str) -> Path:
    """A shipped experiment file, e.g. experiment_file("search", "demo_grid_sec.yaml")."""
    return experiments_dir().joinpath(*parts)
