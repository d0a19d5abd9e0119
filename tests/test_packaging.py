"""What `pip install .` (not only an editable install) puts into the package."""
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_directory_is_listed_in_pyproject():
    # setuptools installs only the packages pyproject lists: a subpackage left out works in the
    # editable install of `make test` and is missing from a wheel (hpo.studies once was)
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(init.parent.relative_to(ROOT).parts)
             for top in ("envs", "hpo", "reports") for init in (ROOT / top).rglob("__init__.py")}
    assert found == listed
