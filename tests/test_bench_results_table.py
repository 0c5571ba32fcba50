"""The benchmarks' Markdown results table (bench/results_table.py), against a table written by hand."""

from bench.results_table import ResultsTable


def test_the_table_prints_as_it_grows_and_writes_caption_header_alignment_and_rows(tmp_path, capsys):
    table = ResultsTable("Caption.", ["policy", "B", "ms"], text_columns=2)
    table.add({"policy": "bc_rnn", "B": "8", "ms": "1.5", "unused": "x"})
    table.write(tmp_path / "table.md")
    table.write(None)  # no --out: nothing written
    expected = "Caption.\n\n| policy | B | ms |\n|---|---|---:|\n| bc_rnn | 8 | 1.5 |\n"
    assert (tmp_path / "table.md").read_text() == expected
    assert capsys.readouterr().out == expected
