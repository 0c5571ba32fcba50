"""Training runs in fresh processes, for the tests that kill a run and resume it as a user would."""

from __future__ import annotations

import pathlib
import signal
import subprocess
import time


def finish(process: subprocess.Popen, timeout: float) -> None:
    """Waits for ``process`` (started with ``stderr=PIPE``, text) and fails with the end of its stderr unless it
    exits with 0."""
    _, errors = process.communicate(timeout=timeout)
    assert process.returncode == 0, errors[-3000:]


def sigkill_once_exists(process: subprocess.Popen, path: pathlib.Path, timeout: float, poll: float) -> None:
    """SIGKILLs ``process`` as soon as ``path`` exists (checked every ``poll`` seconds), or once it has ended or
    ``timeout`` seconds have passed, and waits for it."""
    deadline = time.time() + timeout
    while time.time() < deadline and process.poll() is None and not path.exists():
        time.sleep(poll)
    process.send_signal(signal.SIGKILL)
    process.wait()
