"""The Markdown results table of a benchmark: printed as it grows (a row per measurement, flushed, so a long run
shows its results as they come) and written to ``--out`` at the end."""

from __future__ import annotations

import pathlib
from collections.abc import Sequence


class ResultsTable:
    """A caption, then a table of ``columns``: the first ``text_columns`` left-aligned, the others (numbers)
    right-aligned."""

    def __init__(self, caption: str, columns: Sequence[str], text_columns: int):
        self.columns = list(columns)
        self.lines = [caption, "", "| " + " | ".join(self.columns) + " |",
                      "|" + "---|" * text_columns + "---:|" * (len(self.columns) - text_columns)]
        print("\n".join(self.lines), flush=True)

    def add(self, row: dict[str, str]) -> None:
        """Appends and prints the row of ``row[column]`` for every column."""
        self.lines.append("| " + " | ".join(row[key] for key in self.columns) + " |")
        print(self.lines[-1], flush=True)

    def write(self, path: str | pathlib.Path | None) -> None:
        """Writes the caption and the table to ``path`` (nothing when None)."""
        if path:
            pathlib.Path(path).write_text("\n".join(self.lines) + "\n")
