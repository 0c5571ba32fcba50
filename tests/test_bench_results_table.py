"""The benchmarks' Markdown results table (bench/results_table.py), against a table written by hand."""

import importlib.util
import pathlib

# bench/ is a folder of scripts run from the repository root (`python -m bench.models`), not an installed
# package: the module is loaded from its file.
_SPEC = importlib.util.spec_from_file_location(
    "results_table", pathlib.Path(__file__).resolve().parents[1] / "bench" / "results_table.py")
_MODULE = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(_MODULE)
ResultsTable = _MODULE.ResultsTable


def test_the_table_prints_as_it_grows_and_writes_caption_header_alignment_and_rows(tmp_path, capsys):
    table = ResultsTable("Caption.", ["policy", "B", "ms"], text_columns=2)
    table.add({"policy": "bc_rnn", "B": "8", "ms": "1.5", "unused": "x"})
    table.write(tmp_path / "table.md")
    table.write(None)  # no --out: nothing written
    expected = "Caption.\n\n| policy | B | ms |\n|---|---|---:|\n| bc_rnn | 8 | 1.5 |\n"
    assert (tmp_path / "table.md").read_text() == expected
    assert capsys.readouterr().out == expected
