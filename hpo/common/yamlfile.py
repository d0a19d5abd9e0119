"""The one reader of the tool's YAML files (study definitions, run files).

Bounded by design: YAML aliases are refused (a few hundred bytes of nested aliases expand to
gigabytes: the "billion laughs"), and so are files over MAX_BYTES; the text must be UTF-8.
Errors are InputErrors that name the file and, for a syntax error, the line.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from envs.errors import InputError

MAX_BYTES = 1_000_000


class _NoAliasLoader(yaml.SafeLoader):
    """SafeLoader that refuses aliases (anchors alone are harmless)."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise InputError(f"YAML aliases (*{event.anchor}) are not supported, at line {event.start_mark.line + 1}; "
                             "write the values out")
        return super().compose_node(parent, index)

    def construct_mapping(self, node, deep=False):
        # PyYAML keeps the last of two equal keys without a word: refuse them instead
        if isinstance(node, yaml.MappingNode):
            lines: dict = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                line = key_node.start_mark.line + 1
                try:
                    if key in lines:
                        raise InputError(f"duplicate key {str(key)[:80]!r} at line {line} (first at line "
                                         f"{lines[key]}); a key may appear once")
                    lines[key] = line
                except TypeError:   # an unhashable key: SafeLoader's own error follows
                    continue
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: str | Path) -> Any:
    """The content of the YAML file `path`; InputError for a missing, oversized or malformed file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    if path.stat().st_size > MAX_BYTES:
        raise InputError(f"{path}: {path.stat().st_size} bytes; a YAML file is at most {MAX_BYTES} bytes")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror})") from None
    try:
        return yaml.load(text, Loader=_NoAliasLoader)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or type(exc).__name__
        raise InputError(f"{path}: not valid YAML{where} ({str(problem)[:200]})") from None
    except ValueError as exc:
        # a value the YAML constructors cannot convert, e.g. an integer of more than 4300 digits
        # (Python's int-from-string limit)
        raise InputError(f"{path}: a value cannot be read ({str(exc)[:200]})") from None
