"""The project speaks of the product, not of how it was made: no development history outside CHANGELOG.md.

A measured figure names its commit, command and machine; when something changed goes to the changelog. This
scans every tracked text file (docs, results, code and its comments, scripts) for the words of a development log.
pytest's own vocabulary ("test session", ``scope="session"``) is allowed.
"""

from __future__ import annotations

import pathlib
import re
import subprocess

REPO = pathlib.Path(__file__).resolve().parents[1]
ALLOWED_FILES = {"CHANGELOG.md", "tests/test_no_history.py"}
TEXT_SUFFIXES = {".md", ".py", ".toml", ".sh", ".txt", ".cfg", ".json", ".yaml", ".yml"}
# Words of a development log: sessions of work, numbered issues and rounds, machines lent or refused.
HISTORY = re.compile(r"\bsessions?\b|\bissue \d+|\bround \d+ of work|\blease[sd]?\b|\bsubagents?\b|"
                     r"\bhelper sessions?\b|\bfailed to start\b", re.IGNORECASE)
PYTEST_VOCABULARY = re.compile(r"test[- ]session|scope=.session|session-scoped|pytest|the session's temporary|"
                               r"session ends|the whole session", re.IGNORECASE)


def tracked_text_files() -> list[pathlib.Path]:
    names = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    return [REPO / name for name in names
            if name not in ALLOWED_FILES and pathlib.Path(name).suffix in TEXT_SUFFIXES and (REPO / name).exists()]


def history_lines(text: str) -> list[int]:
    """The numbers of the lines of ``text`` that read like a development log."""
    return [number for number, line in enumerate(text.splitlines(), 1)
            if HISTORY.search(line) and not PYTEST_VOCABULARY.search(line)]


def test_no_development_history_outside_the_changelog():
    found = []
    for path in tracked_text_files():
        lines = path.read_text(errors="replace").splitlines()
        found += [f"{path.relative_to(REPO)}:{n}: {lines[n - 1].strip()[:120]}"
                  for n in history_lines("\n".join(lines))]
    assert not found, "development history (move it to CHANGELOG.md):\n" + "\n".join(found)


def test_the_scan_finds_history_and_spares_pytest():
    text = "Measured in session 8.\nA session-scoped fixture (pytest).\nSee issue 24 §3.\nA plain line.\n"
    assert history_lines(text) == [1, 3]
