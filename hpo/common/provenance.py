"""Where and with what a result was made: package versions and the git revision of this checkout.

Stored with every run record and study, so a number can be traced to the code that made it.
"""
from __future__ import annotations

import sys
from importlib import metadata
from pathlib import Path

VERSIONED_PACKAGES = ("torch", "stable-baselines3", "gymnasium", "numpy", "optuna", "pandas",
                      "gym-electric-motor")


def package_versions() -> dict[str, str]:
    versions = {"python": sys.version.split()[0]}
    for name in VERSIONED_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def git_revision(repo: Path = Path(__file__).resolve().parents[2]) -> str:
    """HEAD's commit, read from .git directly (no git binary needed); 'unknown' outside a repo.

    In a linked worktree .git is a file naming the worktree's git directory, whose `commondir`
    holds the branches."""
    git = repo / ".git"
    try:
        if git.is_file():
            git = (repo / git.read_text().strip().removeprefix("gitdir: ")).resolve()
        common = (git / (git / "commondir").read_text().strip()).resolve() if (git / "commondir").is_file() else git
        head = (git / "HEAD").read_text().strip()
        if not head.startswith("ref: "):
            return head
        ref = head[5:]
        for base in (git, common):
            if (base / ref).is_file():
                return (base / ref).read_text().strip()
        for line in (common / "packed-refs").read_text().splitlines():
            if line.endswith(" " + ref):
                return line.split()[0]
    except OSError:
        pass
    return "unknown"


def provenance() -> dict:
    """{"versions": package_versions(), "git_revision": git_revision()}: what a study stores at launch."""
    return {"versions": package_versions(), "git_revision": git_revision()}
