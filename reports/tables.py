"""Result tables written twice: CSV for tools, Markdown for people."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

MISSING = "n/a"   # what a Markdown cell says where the table has no value (NaN, None)


def markdown_table(table: pd.DataFrame, floatfmt: str = ".5g", index: bool = True) -> str:
    """`table` as Markdown; absent values read "n/a" (tabulate only replaces None, not NaN)."""
    present = table.astype(object).where(table.notna(), None)
    return present.to_markdown(floatfmt=floatfmt, missingval=MISSING, index=index)


def write_table(table: pd.DataFrame, stem: Path, floatfmt: str = ".5g") -> tuple[Path, Path]:
    """Write `table` to `stem`.csv and `stem`.md; returns both paths."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    csv, markdown = stem.with_suffix(".csv"), stem.with_suffix(".md")
    table.to_csv(csv)
    markdown.write_text(markdown_table(table, floatfmt) + "\n")
    return csv, markdown
