"""The watchdog ends a wait that makes no progress, and only such a wait; the study records a stalled or failed
cell and goes on with the others."""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import subprocess
import sys
import textwrap
import threading

import pytest

from mee_jax import watchdog
from mee_jax.study import runner
from mee_jax.study.files import FAILED_FILE

REPO = pathlib.Path(__file__).resolve().parents[1]


def _run(body: str, timeout: float = 60) -> subprocess.CompletedProcess:
    program = "from mee_jax import watchdog\nimport threading, time\n" + textwrap.dedent(body)
    return subprocess.run([sys.executable, "-c", program], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, check=False)


def test_a_wait_without_progress_or_cpu_ends_the_process_with_one_line():
    result = _run("""
        with watchdog.watch("evaluation", "suite object", timeout=2):
            watchdog.beat("object: 50/100 episodes")
            threading.Event().wait()  # blocked at 0% CPU, as a deadlocked XLA call is
    """)
    assert result.returncode == watchdog.STALLED_EXIT_CODE
    lines = [line for line in result.stderr.splitlines() if line.startswith("stalled")]
    assert len(lines) == 1
    assert "evaluation (suite object)" in lines[0] and "last progress: object: 50/100 episodes" in lines[0]


def test_computing_or_reporting_progress_is_not_a_stall():
    result = _run("""
        with watchdog.watch("training", "busy", timeout=2):
            end = time.monotonic() + 5
            while time.monotonic() < end:  # computing: the process uses CPU
                pass
        with watchdog.watch("training", "beating", timeout=2):
            for step in range(5):
                time.sleep(1)  # idle, but it reports progress every second
                watchdog.beat(f"step {step}")
        with watchdog.watch("training", "off", timeout=0):
            time.sleep(3)
        print("finished")
    """)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["finished"]


def test_the_stall_hook_runs_before_the_process_ends(tmp_path):
    marker = tmp_path / "why.txt"
    result = _run(f"""
        import pathlib
        hook = lambda message: pathlib.Path({str(marker)!r}).write_text(message)
        with watchdog.watch("dataset building", "suite goal", timeout=1, on_stall=hook):
            threading.Event().wait()
    """)
    assert result.returncode == watchdog.STALLED_EXIT_CODE
    assert marker.read_text().startswith("stalled: no progress") and "suite goal" in marker.read_text()


def test_beat_outside_a_watch_does_nothing_and_the_flag_refuses_bad_seconds():
    watchdog.beat("nothing is watched")
    parser = argparse.ArgumentParser()
    watchdog.add_timeout_flag(parser)
    assert parser.parse_args(["--stall-timeout", "0"]).stall_timeout == 0
    assert parser.parse_args([]).stall_timeout == watchdog.DEFAULT_TIMEOUT_S
    for bad in ("-1", "nan", "inf", "soon"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--stall-timeout", bad])
    with pytest.raises(ValueError, match="timeout"), watchdog.watch("x", timeout=-1):
        pass


@dataclasses.dataclass(frozen=True)
class _Cell:
    key: str


def _behave(cells, run_dirs, *, trials, eval_seed):
    """What a fake group (one cell) does in its process, by its key."""
    if cells[0].key == "stalls":
        threading.Event().wait()
    if cells[0].key == "raises":
        raise ValueError("a bad value in the cell")
    run_dirs[0].mkdir(parents=True, exist_ok=True)
    (run_dirs[0] / "done").write_text("yes")


def _fake_group_process(cells, run_dirs, trials, eval_seed, compilation_cache, stall_timeout):
    runner._run_group = _behave  # in the group's own process only
    runner._group_process(cells, run_dirs, trials, eval_seed, compilation_cache, 2)


def test_the_study_records_a_stalled_and_a_failed_cell_and_finishes_the_others(tmp_path, monkeypatch):
    cells = [_Cell("stalls"), _Cell("raises"), _Cell("works")]
    run_dir = {cell.key: tmp_path / cell.key for cell in cells}
    (tmp_path / "works").mkdir()
    (tmp_path / "works" / FAILED_FILE).write_text("{}")  # a failure of an earlier attempt: retried, then gone
    monkeypatch.setattr(runner, "_group_process", _fake_group_process)
    outcomes = {}
    runner._run_in_processes([[cell] for cell in cells], run_dir, 2,
                             lambda group, seconds, failure: outcomes.update({group[0].key: failure}),
                             trials=1, eval_seed=None, compilation_cache=None, stall_timeout=2)
    assert outcomes["works"] is None and (tmp_path / "works" / "done").exists()
    assert not (tmp_path / "works" / FAILED_FILE).exists()
    assert outcomes["stalls"]["exit_code"] == watchdog.STALLED_EXIT_CODE
    assert "stalled: no progress" in outcomes["stalls"]["message"] and "stalls" in outcomes["stalls"]["message"]
    assert outcomes["raises"]["message"] == "ValueError: a bad value in the cell"
    recorded = json.loads((tmp_path / "raises" / FAILED_FILE).read_text())
    assert recorded == outcomes["raises"]
