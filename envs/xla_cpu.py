"""The XLA:CPU settings MuJoCo-MJX programs need; set them before any JAX computation (XLA reads its flags and
environment when the first backend starts, not when ``jax`` is imported).

* ``--xla_cpu_enable_concurrency_optimized_scheduler=false``: without it XLA can hang forever on some MJX
  programs with large batches on small CPUs.
* One XLA host device by default: XLA:CPU's intra-op pool already spreads one program's operations over the
  cores, and on the 2-core CPU splitting the demo's train step over two devices made it slower (steady 71 against
  111 steps/s on one device, bench/results/host_devices_cpu.md); on a CPU the environments' physics runs in
  MuJoCo C on its own threads. An MJX rollout on a CPU (``--physics mjx``) can still be split over the cores as
  devices (`envs.rollout.spread_over_devices`): ask for them with ``host_devices`` or
  ``--xla_force_host_platform_device_count=N`` in ``XLA_FLAGS``. This only concerns the CPU platform; on a
  machine with a GPU the GPU stays the default device.
* ``PJRT_NPROC``, the size of XLA:CPU's intra-op thread pool, set to devices + cores (see `intra_op_threads`):
  with the default (one thread per core) two devices' MJX programs deadlock on a 2-core CPU.

The product's entry points call ``mee_jax.platform.configure``, which applies these settings and adds the
product-wide ones (the persistent compilation cache). They live here, on the environments' side, because
``envs`` never imports ``mee_jax`` (the layer rule of docs/architecture.md) and the environments' own command
line (``python -m envs.show``) needs them too: it calls `configure_cpu` directly.
"""

from __future__ import annotations

import os

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
# XLA:CPU reads the size of its intra-op thread pool from this variable when the CPU client starts (default: the
# number of cores the process may run on).
POOL_SIZE_VARIABLE = "PJRT_NPROC"


def cpu_cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0))


def intra_op_threads(host_devices: int, cores: int) -> int:
    """Threads XLA:CPU's intra-op pool needs so that ``host_devices`` programs running at once cannot deadlock.

    The pool runs the programs' operations, and jaxlib's batched LAPACK kernels (the Cholesky factorisation MJX
    calls in every physics step, for the mass matrix, the Newton solver and the implicit integrator) split their
    batch into tasks on that same pool and block the calling thread until the tasks are done. When every pool
    thread is such a waiting caller, no thread is left to run the tasks, and the process waits forever at 0% CPU
    (seen with an Object evaluation over 2 host devices on a 2-core CPU, whose default pool has 2 threads;
    ``bench/cpu_lapack_deadlock.py`` reproduces it in a few lines, docs/architecture.md). One program per device
    blocks at most one thread at a time (its Cholesky calls depend on each other), so devices + cores threads
    always leave the cores' worth free to run the tasks. Waiting threads use no CPU, so the larger pool costs
    nothing while nothing waits.
    """
    return host_devices + cores


def configure_cpu(host_devices: int | None = None) -> None:
    """Sets the flags above in ``XLA_FLAGS`` and the pool size in ``PJRT_NPROC``, keeping any the user set.

    ``host_devices``: XLA CPU devices (default: one; a device count already in ``XLA_FLAGS`` wins, and the pool
    is sized for that count).
    """
    flags = os.environ.get("XLA_FLAGS", "").split()
    if CPU_SCHEDULER_FLAG not in flags:
        flags.append(CPU_SCHEDULER_FLAG)
    counts = [flag for flag in flags if flag.startswith(DEVICE_COUNT_FLAG + "=")]
    if counts:
        host_devices = int(counts[-1].split("=", 1)[1])
    else:
        host_devices = host_devices or 1
        flags.append(f"{DEVICE_COUNT_FLAG}={host_devices}")
    os.environ["XLA_FLAGS"] = " ".join(flags)
    os.environ.setdefault(POOL_SIZE_VARIABLE, str(intra_op_threads(host_devices, cpu_cores())))
