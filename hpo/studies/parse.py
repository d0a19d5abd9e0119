"""Small checks shared by the study-file parsers: each raises InputError naming the field."""
from __future__ import annotations

import dataclasses
from typing import Any

from envs.errors import InputError
from envs.testcases import check_count as count  # noqa: F401  (the one count check, re-exported)


def check_keys(data: dict[str, Any], allowed: list[str] | type, prefix: str = "") -> None:
    """Refuse keys of `data` outside `allowed` (a list of names, or a dataclass's fields)."""
    if dataclasses.is_dataclass(allowed):
        allowed = [f.name for f in dataclasses.fields(allowed)]
    for key in data:
        if key not in allowed:
            raise InputError(f"unknown field {prefix}{key!s}; allowed: {', '.join(allowed)}")


def mapping(name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise InputError(f"{name}: expected a mapping, got {type(value).__name__}")
    return dict(value)


def flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise InputError(f"{name} = {value!r} must be true or false")
    return value
