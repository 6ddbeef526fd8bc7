"""m23d_infer.tables: the one text/Markdown table writer (runtime eval report and bench scripts)."""

from m23d_infer.tables import column_widths, markdown_table, text_table


def test_text_table_aligns_columns():
    head, rows = ["", "a", "bbb"], [["long name", "1", "2"], ["x", "333", "4"]]
    assert column_widths(head, rows) == [9, 3, 3]
    assert text_table(head, rows).splitlines() == [
        "          |   a | bbb",
        "----------+-----+----",
        "long name |   1 |   2",
        "        x | 333 |   4",
    ]
    assert text_table(head, rows, left_columns=1).splitlines()[3] == "x         | 333 |   4"


def test_markdown_table_plain_and_aligned():
    head, rows = ["k", "value"], [["a", "1"]]
    assert markdown_table(head, rows) == "| k | value |\n| --- | --- |\n| a | 1 |"
    assert markdown_table(head, rows, align=True) == "| k | value |\n|---|-------|\n| a |     1 |"
