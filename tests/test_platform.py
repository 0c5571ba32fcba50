"""The process-wide XLA settings (mee_jax.platform, built on envs.xla_cpu), and the two-device CPU deadlock they
prevent."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

from envs import xla_cpu
from mee_jax import platform

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_the_pool_has_a_thread_per_device_beyond_the_cores():
    assert xla_cpu.intra_op_threads(2, 2) == 4
    assert xla_cpu.intra_op_threads(4, 2) == 6
    assert xla_cpu.intra_op_threads(1, 16) == 17


# The product's entry points configure through mee_jax.platform; envs.show through envs.xla_cpu alone.
@pytest.mark.parametrize("configure", [platform.configure, xla_cpu.configure_cpu], ids=["mee_jax", "envs"])
def test_configure_sets_the_flags_and_the_pool_and_keeps_the_users(monkeypatch, configure):
    cores = len(os.sched_getaffinity(0))
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv("PJRT_NPROC", raising=False)
    configure(host_devices=3)
    flags = os.environ["XLA_FLAGS"].split()
    assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in flags
    assert "--xla_force_host_platform_device_count=3" in flags
    assert os.environ["PJRT_NPROC"] == str(3 + cores)

    # A device count and a pool size the user set win; the pool follows the user's device count.
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=5")
    monkeypatch.delenv("PJRT_NPROC")
    configure(host_devices=2)
    assert os.environ["XLA_FLAGS"].split().count("--xla_force_host_platform_device_count=5") == 1
    assert os.environ["PJRT_NPROC"] == str(5 + cores)
    monkeypatch.setenv("PJRT_NPROC", "9")
    configure()
    assert os.environ["PJRT_NPROC"] == "9"


_UNDER_CONFIGURE = """
from mee_jax import platform
platform.configure(host_devices=2)
from bench.cpu_lapack_deadlock import factorise_repeatedly
print(factorise_repeatedly())
"""


@pytest.mark.slow
def test_two_devices_finish_the_batched_cholesky_loop_under_a_competing_load():
    """The reduced deadlock (bench/cpu_lapack_deadlock.py) under the entry points' settings, with both cores
    kept busy by other processes. With the pool at its old size (one thread per core) this program waits
    forever at 0% CPU; a hang fails here at the timeout instead of stalling the test run."""
    environment = {key: value for key, value in os.environ.items() if key not in ("XLA_FLAGS", "PJRT_NPROC")}
    load = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        result = subprocess.run([sys.executable, "-c", _UNDER_CONFIGURE], cwd=REPO, env=environment,
                                capture_output=True, text=True, timeout=300, check=False)
    finally:
        for process in load:
            process.kill()
            process.wait()
    assert result.returncode == 0, result.stderr[-2000:]
    assert float(result.stdout.split()[-1]) > 0
