"""The report of a real stored sweep (reports.report via `sec-hpo report`): every figure and table
on the page with a caption, the tables' numbers equal to a direct computation from the stored
cells, failed cells said on the page, the page in headless Chromium; and `sec-hpo paper`'s scales.

One small sweep for the module: grid, tiny networks, 300 steps, sec-ddpg and ddpg x seeds 0, 1
trained; seed 2 of both methods fails without training (its cell directory looks complete but its
result cannot be read)."""
import re
from html.parser import HTMLParser
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats

from envs.errors import InputError
from envs.testcases import BlockMetric
from hpo.agents import schema
from hpo.cli import main as cli
from hpo.pipelines import paper, scales
from hpo.sweeps import engine as sweep_engine
from hpo.sweeps import results as sweep_results

from helpers import open_in_chromium

METHODS = ["sec-ddpg", "ddpg"]
CASES = ["steady-state", "load-steps"]
TINY = {"benchmark": "grid", "method": "sec-ddpg", "algo": "ddpg", "steps": 300,
        "config": {"actor_layers": 1, "actor_neurons": 10, "critic_layers": 1, "critic_neurons": 16,
                   "batch_size": 16, "train_freq": 50, "episode_steps": 150, "learning_starts": 50}}
FIGURES = ["learning_curves", "box_steady-state_mean_reward", "box_steady-state_mean_reward_noise_free",
           "box_steady-state_rms_error", "box_load-steps_mean_reward", "box_load-steps_mean_reward_noise_free",
           "steady_state_blocks", "timeseries_load-steps", "integrator_states_worst_sec"]
TABLES = ["pi_baseline", "cells_not_done", "paper_table", "seed_statistics", "sec_vs_ddpg", "control_metrics"]


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    work = tmp_path_factory.mktemp("sweep")
    run_file = work / "tiny.yaml"
    run_file.write_text(yaml.safe_dump(TINY))
    url = f"sqlite:///{work / 'sweeps.db'}"
    common = dict(source=str(run_file), methods=METHODS, workers=1, name="tiny", test_cases=CASES,
                  storage_url=url, root=work / "runs", progress=False)
    sweep_engine.run(seeds="0-1", **common)
    problem = sweep_results.results("tiny", storage_url=url).definition.problem
    for method in METHODS:
        broken = problem.run_dir(problem.cell({"config": "tiny", "method": method, "seed": 2}))
        broken.mkdir(parents=True)
        (broken / "COMPLETE").write_text("")
        (broken / "cell.json").write_text("{not json")
    sweep_engine.run(seeds="2", **common)
    out = work / "report"
    assert cli.main(["report", "--sweep", "tiny", "--out", str(out), "--storage", url]) == 0
    return SimpleNamespace(url=url, out=out, index=out / "index.html", results=sweep_results.results("tiny",
                                                                                                     storage_url=url))


class Page(HTMLParser):
    """Images with their captions, table captions and the page's text."""

    def __init__(self):
        super().__init__()
        self.images, self.captions, self.text, self._in = [], [], [], None

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.images.append(dict(attrs)["src"])
        if tag in ("figcaption", "p"):
            self._in, self._buffer = tag, []

    def handle_endtag(self, tag):
        if tag == self._in:
            self.captions.append("".join(self._buffer))
            self._in = None

    def handle_data(self, data):
        self.text.append(data)
        if self._in:
            self._buffer.append(data)


def read_page(index: Path) -> Page:
    parsed = Page()
    parsed.feed(index.read_text())
    return parsed


def done_values(cells: pd.DataFrame, method: str, column: str) -> pd.Series:
    rows = cells[(cells["method"] == method) & (cells["state"] == "done")]
    return rows.set_index("seed")[column].astype(float).sort_index()


@pytest.mark.slow
def test_every_figure_and_table_is_written_and_shown_with_a_caption(stored):
    parsed = read_page(stored.index)
    assert sorted(parsed.images) == sorted(f"{stem}.png" for stem in FIGURES)
    for stem in FIGURES:
        assert (stored.out / f"{stem}.png").stat().st_size > 0 and (stored.out / f"{stem}.pdf").is_file()
    for stem in TABLES:
        for suffix in (".csv", ".md", ".tex"):
            assert (stored.out / "tables" / f"{stem}{suffix}").is_file()
    figure_captions = [c for c in parsed.captions if c.endswith("(PDF)")]
    assert len(figure_captions) == len(FIGURES) and all(len(c) > 40 for c in figure_captions)
    text = " ".join(parsed.text)
    assert not re.search(r"\bnan\b", text, re.IGNORECASE)
    # learning curves and box plots hold only the seeds that finished (2 of 3 per method)
    assert "sec-ddpg: 2 runs" in text and re.search(r"(?<!sec-)ddpg: 2 runs", text)
    assert "sec-ddpg n = 2, ddpg n = 2" in text
    # the best agents re-evaluated from their models score what the sweep stored
    assert text.count("mean rewards equal the stored ones") == 2
    card = (stored.out / "card.md").read_text()
    assert "test seeds: 3: 0-2" in card and "tuning seeds: none" in card
    assert "| sweep tiny | 1200 |" in card  # 2 methods x 2 done seeds x 300 steps; the failed cells trained nothing


def test_failed_cells_are_said_on_the_page_and_counted_in_the_tables(stored):
    text = " ".join(read_page(stored.index).text)
    assert "1 item(s) not shown" in text and "2 of 6 cells not done" in text
    assert "sec-ddpg seed 2 (tiny) failed: JSONDecodeError" in text
    not_done = pd.read_csv(stored.out / "tables" / "cells_not_done.csv")
    assert sorted(zip(not_done["method"], not_done["seed"], not_done["state"])) == \
        [("ddpg", 2, "failed"), ("sec-ddpg", 2, "failed")]
    statistics = pd.read_csv(stored.out / "tables" / "seed_statistics.csv", index_col=[0, 1])
    assert (statistics["seeds"] == 2).all() and (statistics["failed or missing"] == 1).all()


def test_table_numbers_equal_a_direct_computation_from_the_stored_cells(stored):
    cells, baseline = stored.results.cells, stored.results.baseline
    tables = stored.out / "tables"
    statistics = pd.read_csv(tables / "seed_statistics.csv", index_col=[0, 1])
    failure = "failure rate (below 2 x PI)"
    for case in CASES:
        pi = baseline[case]["mean_reward"]
        for method in METHODS:
            values = done_values(cells, method, f"{case}:mean_reward").to_numpy()
            row = statistics.loc[(case, method)]
            assert float(row["median"]) == pytest.approx(np.median(values), rel=1e-12)
            assert float(row["IQR q25"]) == pytest.approx(np.percentile(values, 25), rel=1e-12)
            assert float(row["IQM"]) == pytest.approx(stats.trim_mean(values, 0.25), rel=1e-12)
            assert float(row[failure]) == pytest.approx(np.mean(values < 2 * pi))

    # the paper table: the best seed per method on the selection case (steady-state here: the sweep
    # has no validation case), reported on every case; PI = the stored baseline
    table = pd.read_csv(tables / "paper_table.csv", index_col=0)
    for label, method in (("best SEC", "sec-ddpg"), ("best DDPG", "ddpg")):
        best = done_values(cells, method, "steady-state:mean_reward").idxmax()
        for case in CASES:
            assert float(table.loc[case, label]) == pytest.approx(
                done_values(cells, method, f"{case}:mean_reward")[best], rel=1e-12)
    for case in CASES:
        assert float(table.loc[case, "PI"]) == pytest.approx(baseline[case]["mean_reward"], rel=1e-12)
        assert float(table.loc[case, "best SEC over best DDPG (%)"]) == pytest.approx(
            100 * (1 - float(table.loc[case, "best SEC"]) / float(table.loc[case, "best DDPG"])), rel=1e-9)
    assert float(table.loc["steady-state", "paper SEC"]) == -0.0273

    versus = pd.read_csv(tables / "sec_vs_ddpg.csv", index_col=0)
    for case in CASES:
        sec = done_values(cells, "sec-ddpg", f"{case}:mean_reward")
        ddpg = done_values(cells, "ddpg", f"{case}:mean_reward")
        assert int(versus.loc[case, "pairs"]) == 2
        assert float(versus.loc[case, "P(SEC beats DDPG)"]) == pytest.approx(
            np.mean((sec > ddpg) + 0.5 * (sec == ddpg)))
        assert float(versus.loc[case, "Mann-Whitney U p"]) == pytest.approx(
            stats.mannwhitneyu(sec, ddpg, alternative="two-sided").pvalue, rel=1e-12)

    control = pd.read_csv(tables / "control_metrics.csv", index_col=[0, 1])
    assert float(control.loc[("steady-state", "ddpg median (2 seeds)"), "rms_error"]) == pytest.approx(
        done_values(cells, "ddpg", "steady-state:rms_error").median(), rel=1e-12)
    assert float(control.loc[("steady-state", "PI"), "offset_v_d"]) == pytest.approx(
        baseline["steady-state"]["offset_v_d"], rel=1e-12)


def test_block_means_are_the_steady_state_metric_per_block():
    rewards = -np.random.default_rng(3).random(20 * 500)
    metric = BlockMetric(500, 100)
    expected = rewards.reshape(20, 500)[:, 100:].mean(axis=1)
    np.testing.assert_allclose(metric.block_means(rewards), expected, rtol=1e-13)
    assert metric(rewards) == pytest.approx(expected.mean(), rel=1e-13)


def test_every_image_of_the_real_report_loads_in_chromium_without_a_network_request(stored, chromium, tmp_path):
    check, requests = open_in_chromium(chromium, stored.index, tmp_path)
    assert check == {"images": len(FIGURES), "broken": []}
    assert requests == []


def test_report_of_a_missing_sweep_is_one_line_and_writes_nothing(stored, tmp_path, capsys):
    out = tmp_path / "report"
    assert cli.main(["report", "--sweep", "nosuch", "--out", str(out), "--storage", stored.url]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sec-hpo: error: ") and "nosuch" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert cli.main(["report", "--sweep", "tiny", "--out", str(out), "--storage", stored.url,
                     "--failure-factor", "0.5"]) == 2
    assert "failure factor" in capsys.readouterr().err and not out.exists()


def test_a_removed_or_damaged_done_cell_is_listed_and_the_report_goes_on(stored, tmp_path, capsys):
    """A done cell's run directory deleted, another's config.json garbage: the report is written,
    the card lists both, the best-agent section says which it could not load (no traceback)."""
    cells = stored.results.cells
    done = cells[cells["state"] == "done"].sort_values(["method", "seed"])
    removed, damaged = Path(done["run_dir"].iloc[0]), Path(done["run_dir"].iloc[-1]) / "config.json"
    aside, record = tmp_path / "aside", damaged.read_bytes()
    removed.rename(aside)
    damaged.write_text("{not json")
    try:
        out = tmp_path / "report"
        assert cli.main(["report", "--sweep", "tiny", "--out", str(out), "--storage", stored.url]) == 0
    finally:
        aside.rename(removed)
        damaged.write_bytes(record)
    assert "Traceback" not in capsys.readouterr().err
    card = (out / "card.md").read_text()
    assert "## Damaged run records (2 done cells" in card
    assert "not valid JSON (a damaged run record)" in card and "no such file (not a training run directory)" in card
    assert (out / "index.html").exists()


def test_every_shipped_paper_scale_is_valid_and_small_has_eight_seeds_per_method():
    assert {"demo", "small", "paper"} <= set(scales.scale_names())
    for name in scales.scale_names():
        scale = scales.read_scale(name)
        assert set(scale.benchmarks) == {"grid", "drive"}
        paper.check(scale, ["grid", "drive"], "sqlite:///unused.db")
    small = scales.read_scale("small").benchmarks["grid"]
    assert len(schema.parse_seeds(small.seeds)) >= 8 and small.methods == ("sec-ddpg", "ddpg")


def test_a_bad_scale_file_is_one_line_naming_the_field(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(scales, "SCALES", tmp_path)
    (tmp_path / "demo.yaml").write_text("workers: 2\nbenchmarks:\n  grid:\n    config: paper\n    seeds: 5-3\n"
                                        "    steps: 100\n    colour: red\n")
    with pytest.raises(InputError, match=r"demo.yaml: unknown field benchmarks.grid.colour"):
        scales.read_scale("demo")
    (tmp_path / "demo.yaml").write_text("benchmarks:\n  grid:\n    config: paper\n    seeds: 5-3\n    steps: 100\n")
    out = tmp_path / "out"
    assert cli.main(["paper", "--scale", "demo", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "demo.yaml: benchmarks.grid.seeds: --seeds 5-3: the range is empty" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
    assert cli.main(["paper", "--scale", "demo", "--benchmark", "drive", "--out", str(out)]) == 2
    assert "scale demo has no drive entry" in capsys.readouterr().err and not out.exists()


def test_paper_passes_its_engine_to_the_sweeps_and_refuses_what_the_engine_cannot_train(tmp_path, monkeypatch,
                                                                                       capsys):
    out = tmp_path / "out"
    # a benchmark the engine could not train (as the drive was before it had a batched plant) is
    # refused before the grid's sweep trains anything
    monkeypatch.setattr(schema, "BATCHED_BENCHMARKS", ("grid",))
    assert cli.main(["paper", "--scale", "small", "--benchmark", "both", "--engine", "batched", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "batched engine trains benchmark grid only, got 'drive'" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    monkeypatch.undo()

    seen = {}

    def sweep_run(**kwargs):
        seen.update(kwargs)
        raise InputError("stop after the call")
    monkeypatch.setattr(sweep_engine, "run", sweep_run)
    assert cli.main(["paper", "--scale", "demo", "--engine", "batched", "--batch-size", "4", "--out", str(out)]) == 2
    assert (seen["engine"], seen["batch_size"]) == ("batched", 4)
    assert cli.main(["paper", "--scale", "demo", "--batch-size", "0", "--out", str(tmp_path / "o2")]) == 2
    assert "--batch-size" in capsys.readouterr().err and not (tmp_path / "o2").exists()
