"""Where a study keeps its files, and how it writes them: shared by the runner and the report."""

from __future__ import annotations

import json
import os
import pathlib

RUNS_DIR = "runs"
# A cell whose process failed (an error, or a stall the watchdog ended) leaves this file in its run directory:
# {"message": ..., "exit_code": ...}. The report lists it; running the study again retries the cell.
FAILED_FILE = "failed.json"


def write_json(path: pathlib.Path, value) -> None:
    """Writes ``value`` to ``path`` through a temporary file, so a kill never leaves half a file."""
    temporary = path.with_suffix(path.suffix + ".tmp")
    temporary.write_text(json.dumps(value, indent=2) + "\n")
    os.replace(temporary, path)


def read_failure(run_dir: pathlib.Path) -> dict | None:
    """The failure a cell's last attempt recorded, or None."""
    path = run_dir / FAILED_FILE
    return json.loads(path.read_text()) if path.exists() else None
