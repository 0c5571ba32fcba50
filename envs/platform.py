"""Process-wide XLA settings for the entry points; call `configure` first thing in ``main``, before any JAX
computation (XLA reads its flags when the first backend starts, not when ``jax`` is imported).

* ``--xla_cpu_enable_concurrency_optimized_scheduler=false``: without it XLA can hang forever on some MJX
  programs with large batches on small CPUs.
* One XLA host device per CPU core: XLA runs one program on one core, so a batch of environments (or a
  data-parallel train step) is split over the cores as devices (`envs.rollout.spread_over_devices`). This only
  concerns the CPU platform; on a machine with a GPU the GPU stays the default device.
* The persistent compilation cache, so that a second run of the same program skips its compilation.
"""

from __future__ import annotations

import os
import pathlib

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
# Cache every program, however quick its compile: a warm start of train.py or eval.py compiles a few hundred
# small ones besides the big step and rollout. With JAX's 1 s threshold a warm start took 53 s (train.py) and
# 54 s (eval.py) on 2 busy cores; with 0 it took 35 s and 36 s (bench/results/startup_cpu.md).
MIN_CACHED_COMPILE_SECONDS = 0.0


def configure(compilation_cache: str | pathlib.Path | None = None) -> None:
    """Sets the flags above (keeping any the user set) and, if given, the compilation cache directory."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    if CPU_SCHEDULER_FLAG not in flags:
        flags.append(CPU_SCHEDULER_FLAG)
    if not any(flag.startswith(DEVICE_COUNT_FLAG) for flag in flags):
        flags.append(f"{DEVICE_COUNT_FLAG}={len(os.sched_getaffinity(0))}")
    os.environ["XLA_FLAGS"] = " ".join(flags)
    if compilation_cache is not None:
        import jax

        jax.config.update("jax_compilation_cache_dir", str(compilation_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_CACHED_COMPILE_SECONDS)
