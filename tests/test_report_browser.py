"""index.html opened in headless Chromium (Debian's `chromium`): every image loads and no request
leaves the machine. Chromium is installed here with apt-get where it is missing and the tests run
as root; otherwise they are skipped with one line saying how to install it."""
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from reports import page
from reports.figures import CaptionedFigure, Figure, Missing
from reports.tables import CaptionedTable

from helpers import install_chromium, open_in_chromium


# Marks the DOM once every image has finished: --dump-dom then shows which ones did not load.
def write_report(report: Path) -> Path:
    """A report folder with two figures (one in a subfolder, a space in its name), a table and a
    missing entry."""
    def figure(n: int) -> CaptionedFigure:
        made = Figure(figsize=(3, 2))
        made.subplots().plot(np.arange(n), np.arange(n) ** 2)
        return CaptionedFigure(made, f"figure {n}")
    table = CaptionedTable(pd.DataFrame({"PI": [-0.0332]}, index=["validation"]), "table")
    entries = [page.figure_entry("curves", figure(5), report, "grid_curves"),
               page.figure_entry("box", figure(6), report, "figures/grid box"),
               page.table_entry("results", table, report, "results"),
               page.figure_entry("drive", Missing("no drive sweep"), report, "drive")]
    return page.write_index(report, [page.Section("grid", entries)])


@pytest.mark.slow
def test_every_image_of_the_report_loads_and_the_page_makes_no_network_request(chromium, tmp_path):
    report = tmp_path / "report"
    index = write_report(report)
    check, requests = open_in_chromium(chromium, index, tmp_path)
    assert check == {"images": 2, "broken": []}
    assert requests == []


def test_the_browser_check_catches_a_broken_image_and_an_external_request(chromium, tmp_path):
    report = tmp_path / "report"
    index = write_report(report)
    (report / "grid_curves.png").unlink()
    index.write_text(index.read_text().replace("</body>", '<img src="http://example.invalid/logo.png"></body>'))
    check, requests = open_in_chromium(chromium, index, tmp_path)
    assert check == {"images": 3, "broken": ["grid_curves.png", "http://example.invalid/logo.png"]}
    assert requests == ["http://example.invalid/logo.png"]


def test_without_chromium_or_root_the_skip_says_how_to_install_it(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert install_chromium() == ("/usr/bin/chromium missing; install Debian's package as root: "
                                  "apt-get install -y chromium")
