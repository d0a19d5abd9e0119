"""index.html and the reproducibility card: every entry shown with its caption, absent ones said."""
import re
from html.parser import HTMLParser

import numpy as np
import pandas as pd
import pytest

from envs.errors import InputError
from reports import card, page
from reports.figures import CaptionedFigure, Figure, Missing
from reports.tables import CaptionedTable


class Links(HTMLParser):
    """Every URL the page would load or link: src and href attributes, and url(...) in styles."""

    def __init__(self):
        super().__init__()
        self.images, self.urls, self.text = [], [], []

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name in ("src", "href"):
                self.urls.append(value)
                if tag == "img":
                    self.images.append(value)
            if name == "style":
                self.urls += re.findall(r"url\(([^)]*)\)", value)

    def handle_data(self, data):
        self.text.append(data)
        self.urls += re.findall(r"url\(([^)]*)\)|@import\s+(\S+)", data)


def small_figure(title: str) -> CaptionedFigure:
    figure = Figure(figsize=(3, 2))
    figure.subplots().plot(np.arange(5), np.arange(5) ** 2, label=title)
    return CaptionedFigure(figure, f"caption of {title} <with markup>")


def report_sections(out_dir):
    table = CaptionedTable(pd.DataFrame({"best SEC": [-0.0322, "n/a (no finished seed)"], "PI": [-0.0332, -0.0276]},
                                        index=pd.Index(["validation", "steady-state"], name="test case")),
                           "paper table caption")
    return [
        page.Section("Grid", [page.figure_entry("learning curves", small_figure("curves"), out_dir, "grid_curves"),
                              page.figure_entry("box plot", small_figure("box"), out_dir, "figures/grid box"),
                              page.table_entry("results", table, out_dir, "grid_results")]),
        page.Section("Drive", [page.figure_entry("learning curves", Missing("sweep drive has no finished run"),
                                                 out_dir, "x"),
                               page.TextEntry("card", card.reproducibility_card({"git_revision": "abc123"}))]),
    ]


def test_index_shows_every_figure_table_and_missing_cell_with_relative_offline_links(tmp_path):
    index = page.write_index(tmp_path, report_sections(tmp_path), title="grid & drive")
    parsed = Links()
    parsed.feed(index.read_text())
    text = " ".join(parsed.text)
    assert parsed.images == ["grid_curves.png", "figures/grid%20box.png"]
    for image in ("grid_curves.png", "figures/grid box.png", "grid_curves.pdf", "figures/grid box.pdf"):
        assert (tmp_path / image).is_file()
    for url in parsed.urls:
        assert not re.match(r"^\s*(\w+:|//)", url), url      # no scheme, no network path: files beside the page
        assert not url.startswith("/") and ".." not in url
    assert "caption of curves <with markup>" in text and "paper table caption" in text
    assert {"grid_results.csv", "grid_results.md", "grid_results.tex"} <= set(parsed.urls)
    assert "-0.0322" in text and "n/a (no finished seed)" in text and "-0.0276" in text
    assert "1 item(s) not shown" in text
    assert text.count("sweep drive has no finished run") == 2          # in the summary and in its section
    assert "git revision: `abc123`" in text and "<script" not in index.read_text()


def test_index_refuses_a_figure_outside_the_folder_or_missing_before_writing(tmp_path):
    outside = tmp_path / "elsewhere.png"
    outside.write_bytes(b"\x89PNG")
    report = tmp_path / "report"
    report.mkdir()
    with pytest.raises(InputError, match="outside the report folder"):
        page.write_index(report, [page.Section("s", [page.FigureEntry("f", outside, "c")])])
    with pytest.raises(InputError, match="does not exist"):
        page.write_index(report, [page.Section("s", [page.FigureEntry("f", report / "gone.png", "c")])])
    assert not (report / "index.html").exists()


def test_card_lists_budget_with_pruned_trials_seeds_incumbents_and_versions():
    trials = pd.DataFrame({"state": ["COMPLETE", "PRUNED", "PRUNED", "FAIL"], "env_steps": [50_000, 10_000, 20_000,
                                                                                            500],
                           "cpu_s": [3600.0, 700.0, 1500.0, 20.0]})
    budget = card.study_budget(trials)
    assert budget == {"env_steps": 80_500, "cpu_hours": pytest.approx(5820.0 / 3600),
                      "trials": {"COMPLETE": 1, "FAIL": 1, "PRUNED": 2}}
    text = card.reproducibility_card({
        "search_space": {"learning_rate": "log-uniform [1e-5, 1e-2]"},
        "budget": {"study grid_sec": budget, "sweep": {"env_steps": 100_000, "cpu_hours": 2.0, "trials": {}}},
        "tuning_seeds": [0, 1, 2], "test_seeds": [100, 101],
        "incumbents": {"sec-ddpg": {"learning_rate": 3e-4}}, "versions": {"optuna": "5.1.0"}, "git_revision": "abc"})
    assert "- `learning_rate`: log-uniform \\[1e-5, 1e-2\\]" in text     # brackets escaped: text, not a link
    assert "| study grid_sec | 80500 | 1.62 | COMPLETE 1, FAIL 1, PRUNED 2 |" in text
    assert "| total | 180500 | 3.62 | |" in text
    assert "- tuning seeds: 3: 0-2" in text and "- test seeds: 2: 100-101" in text
    assert "- sec-ddpg: `learning_rate` = 0.0003" in text and "- optuna 5.1.0" in text


def test_card_prints_seed_ranges_and_keeps_markup_in_names_as_text():
    text = card.reproducibility_card({"tuning_seeds": [*range(1000), 5000, 5002, 5003],
                                      "incumbents": {"<b>x</b>": {"lr": "*1*"}}, "budget": {
                                          "study a|b <img src=x onerror=alert(1)>": {"env_steps": 1, "cpu_hours": 0.1,
                                                                                      "trials": {}}}})
    assert "- tuning seeds: 1003: 0-999, 5000, 5002-5003" in text
    assert "- \\<b\\>x\\</b\\>: `lr` = \\*1\\*" in text
    assert "| study a\\|b \\<img src=x onerror=alert(1)\\> | 1 |" in text
    assert re.search(r"(?<!\\)[<>]", text) is None     # no unescaped HTML left


def test_card_says_not_recorded_for_everything_absent():
    text = card.reproducibility_card({})
    assert text.count("not recorded") == 7
