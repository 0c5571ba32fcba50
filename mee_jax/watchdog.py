"""Ends a process that waits without progress, instead of letting it hang.

A long wait on the device (an evaluation batch, a training step, a dataset-building rollout) happens inside
`watch`. Progress is either a `beat` (a stage reporting how far it got) or the process using CPU: a program that
computes, however slowly on a loaded machine, is not hung, while a deadlocked one waits at 0% CPU (the
two-device XLA:CPU deadlock of `envs.xla_cpu.intra_op_threads` waited like that). When a watched wait shows
neither for ``timeout`` seconds, the process prints one line naming the stage, what it was doing and its last
progress, and exits with `STALLED_EXIT_CODE`. ``os._exit`` is the only way out: the waiting thread is blocked
inside XLA and can't be interrupted, and a normal exit would wait for it.

    with watchdog.watch("evaluation", "suite object", timeout=300):
        for batch in batches:
            run(batch)
            watchdog.beat(f"{done}/{total} episodes")

The study runs each cell in its own process, so a stalled cell is recorded as failed and the others go on.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import sys
import threading
import time
from collections.abc import Callable

STALLED_EXIT_CODE = 75  # EX_TEMPFAIL: running the same command again may succeed
DEFAULT_TIMEOUT_S = 300.0
# The process counts as computing while it uses at least this share of one core (a deadlocked one uses ~0: the
# watchdog's own polling takes microseconds a second; a program on a core shared by 20 processes still gets ~5%).
_MIN_CPU_SHARE = 0.01


@dataclasses.dataclass
class _Wait:
    stage: str
    detail: str
    timeout: float
    on_stall: Callable[[str], None] | None = None
    last_progress: str = "none yet"
    since: float = dataclasses.field(default_factory=time.monotonic)
    cpu_since: float = dataclasses.field(default_factory=time.process_time)


_lock = threading.Lock()
_current: list[_Wait] = []  # nested waits; the innermost is watched
_thread: threading.Thread | None = None


def _describe(wait: _Wait, waited: float) -> str:
    return (f"stalled: no progress for {waited:.0f} s in {wait.stage} ({wait.detail}); last progress: "
            f"{wait.last_progress}; the process used no CPU meanwhile, so it waits rather than computes. "
            f"Ending it (exit code {STALLED_EXIT_CODE}); running the same command again retries.")


def _poll() -> None:
    while True:
        time.sleep(1.0)
        with _lock:
            if not _current:
                continue
            wait = _current[-1]
            now, cpu = time.monotonic(), time.process_time()
            waited = now - wait.since
            if cpu - wait.cpu_since >= _MIN_CPU_SHARE * max(waited, 1.0):  # computing: restart the window
                wait.since, wait.cpu_since = now, cpu
                continue
            if waited < wait.timeout:
                continue
            message = _describe(wait, waited)
        print(message, file=sys.stderr, flush=True)
        if wait.on_stall is not None:
            try:
                wait.on_stall(message)
            finally:
                os._exit(STALLED_EXIT_CODE)
        os._exit(STALLED_EXIT_CODE)


def _ensure_thread() -> None:
    global _thread
    if _thread is None:
        _thread = threading.Thread(target=_poll, name="mee-jax-watchdog", daemon=True)
        _thread.start()


@contextlib.contextmanager
def watch(stage: str, detail: str = "", timeout: float | None = DEFAULT_TIMEOUT_S,
          on_stall: Callable[[str], None] | None = None):
    """Watches the block: ``stage`` and ``detail`` name it in the message; ``timeout`` None or 0 turns it off;
    ``on_stall(message)`` runs before the process ends (to record the failure where a caller looks for it)."""
    if not timeout:
        yield
        return
    if timeout < 0:
        raise ValueError(f"watchdog timeout must be >= 0 seconds, got {timeout}")
    wait = _Wait(stage, detail, float(timeout), on_stall)
    with _lock:
        _current.append(wait)
    _ensure_thread()
    try:
        yield wait
    finally:
        with _lock:
            _current.remove(wait)


def show_progress(line: str) -> None:
    """Prints a progress line on stderr and reports it as the innermost watched wait's progress."""
    print(line, file=sys.stderr, flush=True)
    beat(line)


def beat(progress: str, detail: str | None = None) -> None:
    """Reports progress of the innermost watched wait (a no-op outside `watch`); ``detail`` replaces its detail."""
    with _lock:
        if _current:
            wait = _current[-1]
            wait.last_progress = progress
            if detail is not None:
                wait.detail = detail
            wait.since, wait.cpu_since = time.monotonic(), time.process_time()


def _timeout_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds >= 0, got {text}")
    return value


def add_timeout_flag(parser: argparse.ArgumentParser) -> None:
    """``--stall-timeout S`` (default `DEFAULT_TIMEOUT_S`; 0: never), for the entry points that wait on devices."""
    parser.add_argument("--stall-timeout", type=_timeout_seconds, default=DEFAULT_TIMEOUT_S, metavar="S",
                        help="end the process (exit code 75) when a wait on the device makes no progress (no "
                             f"progress line and no CPU use) for S seconds; 0: never (default {DEFAULT_TIMEOUT_S:.0f})")
