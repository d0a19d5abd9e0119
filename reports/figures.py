"""What every report figure is: a matplotlib Figure with its caption, saved as PNG (page) + PDF (paper).

Figures are built on `matplotlib.figure.Figure` directly, never through pyplot's global figure
manager, so building many of them in one process neither needs a display nor leaks memory.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: the report stage runs on servers and in tests

from matplotlib.figure import Figure  # noqa: E402  (after the backend is chosen)


@dataclass
class CaptionedFigure:
    figure: Figure
    caption: str


@dataclass(frozen=True)
class Missing:
    """A figure or table that could not be made, and why (said on the page instead of a blank)."""

    reason: str


def save_figure(figure: Figure, stem: Path, dpi: int = 150) -> tuple[Path, Path]:
    """Write `figure` to `stem`.png and `stem`.pdf; returns both paths."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    png, pdf = stem.with_suffix(".png"), stem.with_suffix(".pdf")
    figure.savefig(png, dpi=dpi, bbox_inches="tight")
    figure.savefig(pdf, bbox_inches="tight")
    return png, pdf


def method_colours(labels) -> dict[str, str]:
    """One colour per method or controller, stable across the figures of a report."""
    cycle = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    return {label: cycle[j % len(cycle)] for j, label in enumerate(labels)}
