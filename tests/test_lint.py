"""The whole tree is clean under the pinned ruff, so CI (which runs the tests) also runs the linter.

ruff's default rule set changes between releases, so the version is pinned in the ``test`` extra of
``pyproject.toml`` and checked here: a different ruff would judge the code by other rules. The linter runs as
``python -m ruff`` from this interpreter, so the one the extra installed is the one that runs.
"""

import pathlib
import re
import subprocess
import sys
import tomllib

REPO = pathlib.Path(__file__).resolve().parents[1]
# Every directory and script of the repository that holds Python (the packages, the scripts, the tests).
LINTED = ("mee_jax", "envs", "bench", "examples", "tests", "train.py", "eval.py")


def _ruff(*args: str, cwd: pathlib.Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ruff", *args], cwd=cwd, capture_output=True, text=True,
                          check=False, timeout=300)


def _pinned_version() -> str:
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    pins = [re.fullmatch(r"ruff==(\S+)", requirement) for requirement in extras["test"]]
    found = [pin.group(1) for pin in pins if pin]
    assert len(found) == 1, f"pyproject.toml: the test extra must pin ruff exactly once (ruff==X.Y.Z): {extras['test']}"
    return found[0]


def test_ruff_is_the_pinned_version():
    result = _ruff("--version")
    assert result.returncode == 0, f"python -m ruff is not installed: pip install -e '.[test]'\n{result.stderr}"
    assert result.stdout.split() == ["ruff", _pinned_version()], result.stdout


def test_ruff_finds_a_known_finding(tmp_path):
    """The check below can fail: ruff run the same way reports an unused import and a loop-variable closure."""
    (tmp_path / "bad.py").write_text("import os\n\nfns = [lambda: i for i in range(3)]\n")
    # The repository's settings (line length, rule set) apply to the probe file too.
    result = _ruff("check", "--no-cache", "--config", str(REPO / "pyproject.toml"), "--output-format", "concise",
                   str(tmp_path / "bad.py"))
    assert result.returncode == 1, result.stdout + result.stderr
    assert "F401" in result.stdout and "B023" in result.stdout, result.stdout


def test_the_tree_is_ruff_clean():
    result = _ruff("check", "--no-cache", "--output-format", "concise", *LINTED)
    assert result.returncode == 0, (
        f"ruff check {' '.join(LINTED)} found problems (exit {result.returncode}):\n{result.stdout}{result.stderr}"
    )
