import pandas as pd

from reports.tables import write_table


def test_write_table_gives_csv_and_markdown_with_the_same_numbers(tmp_path):
    table = pd.DataFrame({"mean_reward": [-0.0274449, -0.0326]}, index=pd.Index(["steady-state", "validation"],
                                                                                name="test_case"))
    csv, markdown, _ = write_table(table, tmp_path / "sub" / "pi")
    pd.testing.assert_frame_equal(pd.read_csv(csv, index_col=0), table)
    lines = markdown.read_text().splitlines()
    assert lines[0].split("|")[1].strip() == "test_case" and "-0.027445" in lines[2]


def test_markdown_tables_say_n_a_where_a_value_is_absent(tmp_path):
    """A drive row has no noise-free metric and test cases have different windows: no `nan` cells."""
    table = pd.DataFrame({"mean_reward": [-0.0276, -2.5e-5], "mean_reward_noise_free": [-0.0012, float("nan")],
                          "window_step_200_to_14_ohm": [None, -0.01]}, index=["grid", "drive"])
    csv, markdown, latex = write_table(table, tmp_path / "t")
    cells = [cell.strip() for line in markdown.read_text().splitlines()[2:] for cell in line.strip("|").split("|")]
    assert "nan" not in cells and "None" not in cells and sum(c.startswith("n/a") for c in cells) == 2
    assert "-0.0012" in cells and "-2.5e-05" in cells
    stored = pd.read_csv(csv, index_col=0)
    assert stored.loc["drive", "mean_reward_noise_free"].startswith("n/a")
    assert float(stored.loc["grid", "mean_reward_noise_free"]) == -0.0012
    assert "nan" not in latex.read_text()
