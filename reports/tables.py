"""Result tables written twice: CSV for tools, Markdown for people."""
from __future__ import annotations

from pathlib import Path

import pandas as pd


def write_table(table: pd.DataFrame, stem: Path, floatfmt: str = ".5g") -> tuple[Path, Path]:
    """Write `table` to `stem`.csv and `stem`.md; returns both paths."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    csv, markdown = stem.with_suffix(".csv"), stem.with_suffix(".md")
    table.to_csv(csv)
    markdown.write_text(table.to_markdown(floatfmt=floatfmt) + "\n")
    return csv, markdown
