"""`index.html` of a report folder: every figure, table and note with its caption, viewable
offline. The page is one self-contained file: inline CSS, no script, no font or stylesheet from
elsewhere; images are the report's own PNGs, linked by paths relative to the folder.

Sections hold entries: `FigureEntry` (a saved PNG, optional PDF), `TableEntry` (a table shown as
HTML, optional links to its CSV/Markdown/LaTeX), `TextEntry` (preformatted text such as the
reproducibility card) and `MissingEntry` (what could not be made and why; listed again at the top).
`figure_entry` and `table_entry` save a built figure or table into the folder and give its entry.
"""
from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence, Union
from urllib.parse import quote

import pandas as pd

from envs.errors import InputError
from reports.figures import CaptionedFigure, Missing, save_figure
from reports.tables import CaptionedTable, TableFiles, formatted, write_table


@dataclass
class FigureEntry:
    title: str
    png: Path
    caption: str
    pdf: Path | None = None


@dataclass
class TableEntry:
    title: str
    table: pd.DataFrame
    caption: str
    files: TableFiles | None = None


@dataclass
class TextEntry:
    title: str
    text: str


@dataclass
class MissingEntry:
    title: str
    reason: str


Entry = Union[FigureEntry, TableEntry, TextEntry, MissingEntry]


@dataclass
class Section:
    title: str
    entries: Sequence[Entry] = field(default_factory=list)


def figure_entry(title: str, made: CaptionedFigure | Missing, out_dir: Path, stem: str) -> FigureEntry | MissingEntry:
    """Save `made` as out_dir/stem.png + .pdf and return its entry (or the missing entry)."""
    if isinstance(made, Missing):
        return MissingEntry(title, made.reason)
    png, pdf = save_figure(made.figure, Path(out_dir) / stem)
    return FigureEntry(title, png, made.caption, pdf)


def table_entry(title: str, made: CaptionedTable, out_dir: Path, stem: str) -> TableEntry:
    return TableEntry(title, made.table, made.caption, write_table(made.table, Path(out_dir) / stem))


_STYLE = """
body { font-family: sans-serif; max-width: 70em; margin: 1em auto; padding: 0 1em; color: #222; }
figure { margin: 1em 0 2em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption, .caption { font-size: 0.9em; color: #444; max-width: 60em; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border-bottom: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th { background: #f4f4f4; } .missing { background: #fff3f0; border-left: 4px solid #c33; padding: 0.4em 0.8em; }
pre { background: #f8f8f8; padding: 0.8em; overflow-x: auto; }
"""


def _link(path: Path, out_dir: Path) -> str:
    """The path relative to the report folder, URL-quoted; the page may link nothing outside it."""
    try:
        relative = path.resolve().relative_to(out_dir.resolve())
    except ValueError:
        raise InputError(f"report file {path} is outside the report folder {out_dir}") from None
    if not path.is_file():
        raise InputError(f"report file {path} does not exist")
    return quote(relative.as_posix())


def _files(links: dict[str, Path | None], out_dir: Path) -> str:
    shown = [f'<a href="{_link(p, out_dir)}">{name}</a>' for name, p in links.items() if p is not None]
    return f" ({', '.join(shown)})" if shown else ""


def _render(entry: Entry, out_dir: Path) -> str:
    title = f"<h3>{html.escape(entry.title)}</h3>"
    if isinstance(entry, FigureEntry):
        if entry.png.suffix.lower() != ".png":
            raise InputError(f"figure {entry.title}: {entry.png} is not a PNG")
        return (f'{title}<figure><img src="{_link(entry.png, out_dir)}" alt="{html.escape(entry.title)}">'
                f"<figcaption>{html.escape(entry.caption)}{_files({'PDF': entry.pdf}, out_dir)}</figcaption></figure>")
    if isinstance(entry, TableEntry):
        files = entry.files
        links = {"CSV": files.csv, "Markdown": files.markdown, "LaTeX": files.latex} if files else {}
        return (f'{title}<p class="caption">{html.escape(entry.caption)}{_files(links, out_dir)}</p>'
                + formatted(entry.table).to_html(escape=True, border=0))
    if isinstance(entry, TextEntry):
        return f"{title}<pre>{html.escape(entry.text)}</pre>"
    if isinstance(entry, MissingEntry):
        return f'{title}<p class="missing">Not shown: {html.escape(entry.reason)}</p>'
    raise InputError(f"report entry of type {type(entry).__name__}: not a figure, table, text or missing entry")


def write_index(out_dir: Path, sections: Sequence[Section], title: str = "sec-hpo report") -> Path:
    """Write out_dir/index.html; every check runs before the file is written."""
    out_dir = Path(out_dir)
    body = [_render(entry, out_dir) for section in sections for entry in section.entries]
    missing = [(s.title, e) for s in sections for e in s.entries if isinstance(e, MissingEntry)]
    parts = [f"<h1>{html.escape(title)}</h1>"]
    if missing:
        items = "".join(f"<li>{html.escape(s)} / {html.escape(e.title)}: {html.escape(e.reason)}</li>"
                        for s, e in missing)
        parts.append(f'<div class="missing"><strong>{len(missing)} item(s) not shown</strong><ul>{items}</ul></div>')
    rendered = iter(body)
    for section in sections:
        parts.append(f"<h2>{html.escape(section.title)}</h2>")
        parts.extend(next(rendered) for _ in section.entries)
    page = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{_STYLE}</style></head>\n<body>\n" + "\n".join(parts) + "\n</body></html>\n")
    index = out_dir / "index.html"
    index.write_text(page, encoding="utf-8")
    return index
