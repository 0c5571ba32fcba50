"""The XLA:CPU deadlock of batched LAPACK calls on several host devices, reduced to a few lines.

    python -m bench.cpu_lapack_deadlock            # the table below, one subprocess per configuration
    python -m bench.cpu_lapack_deadlock --child DEVICES POOL   # one configuration (what the table runs)

A jitted loop factorises a batch of 100 SPD 60×60 matrices (what MJX's physics step does for the mass matrix and
the Newton solver under ``vmap``), sharded over ``DEVICES`` XLA host devices, with an intra-op pool of ``POOL``
threads (``PJRT_NPROC``). jaxlib's batched Cholesky splits its batch into tasks on the intra-op pool and blocks its
calling thread until they finish; the calling threads are pool threads themselves, so when every pool thread is
such a caller nothing runs the tasks and the process waits forever with no CPU use. A configuration that does not
finish within ``--timeout`` seconds is reported as hung (CPU seconds show it waited rather than computed).
`mee_jax.platform.configure` sets ``PJRT_NPROC`` to devices + cores; ``tests/test_platform.py`` runs this program
under that setting with a competing CPU load.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time

BATCH, SIZE, ITERATIONS = 100, 60, 1500


def factorise_repeatedly() -> float:
    """The loop, sharded over every device of this process; returns its seconds. XLA's settings must be in the
    environment before this process starts JAX."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    factors = jax.random.normal(jax.random.PRNGKey(0), (BATCH, SIZE, SIZE))
    matrices = jax.device_put(factors @ jnp.swapaxes(factors, 1, 2) + SIZE * jnp.eye(SIZE), sharding)

    @jax.jit
    def loop(matrices):
        def body(i, x):
            lower, _ = jax.scipy.linalg.cho_factor(x + 1e-3 * i * jnp.eye(SIZE))
            return x + 1e-6 * lower
        return jax.lax.fori_loop(0, ITERATIONS, body, matrices)

    began = time.perf_counter()
    np.asarray(loop(matrices))
    return time.perf_counter() - began


def child(devices: int, pool: int) -> None:
    """Runs the loop with ``devices`` host devices and an intra-op pool of ``pool`` threads."""
    os.environ["XLA_FLAGS"] = ("--xla_cpu_enable_concurrency_optimized_scheduler=false "
                               f"--xla_force_host_platform_device_count={devices}")
    os.environ["PJRT_NPROC"] = str(pool)
    os.environ["JAX_PLATFORMS"] = "cpu"
    print(f"{factorise_repeatedly():.1f}")


def run_configuration(devices: int, pool: int, timeout: float) -> tuple[str, float, float]:
    """(outcome, wall seconds, CPU seconds) of one configuration in a fresh process."""
    began = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        subprocess.run([sys.executable, "-m", "bench.cpu_lapack_deadlock", "--child", str(devices), str(pool)],
                       capture_output=True, text=True, timeout=timeout, check=True)
        outcome = "finished"
    except subprocess.TimeoutExpired:
        outcome = "hung"
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return outcome, time.perf_counter() - began, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--child", nargs=2, type=int, metavar=("DEVICES", "POOL"))
    parser.add_argument("--timeout", type=float, default=90.0, help="seconds before a configuration counts as hung")
    args = parser.parse_args()
    if args.child:
        child(*args.child)
        return
    import jax

    cores = len(os.sched_getaffinity(0))
    print(f"jax {jax.__version__}, {cores} cores; {BATCH} × {SIZE}×{SIZE} Cholesky, {ITERATIONS} iterations")
    print("| host devices | intra-op threads | outcome | wall s | CPU s |\n|---:|---:|---|---:|---:|")
    for devices, pool in ((1, cores), (2, cores), (2, 2 + cores), (4, cores), (4, 4 + cores)):
        outcome, wall, cpu = run_configuration(devices, pool, args.timeout)
        print(f"| {devices} | {pool} | {outcome} | {wall:.1f} | {cpu:.1f} |", flush=True)


if __name__ == "__main__":
    main()
