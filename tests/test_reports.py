import pandas as pd

from reports.tables import write_table


def test_write_table_gives_csv_and_markdown_with_the_same_numbers(tmp_path):
    table = pd.DataFrame({"mean_reward": [-0.0274449, -0.0326]}, index=pd.Index(["steady-state", "validation"], name="test_case"))
    csv, markdown, _ = write_table(table, tmp_path / "sub" / "pi")
    pd.testing.assert_frame_equal(pd.read_csv(csv, index_col=0), table)
    lines = markdown.read_text().splitlines()
    assert lines[0].split("|")[1].strip() == "test_case" and "-0.027445" in lines[2]
