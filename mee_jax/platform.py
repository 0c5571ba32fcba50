"""Process-wide XLA settings of the product's entry points (train.py, eval.py, the dataset builder, the study,
the curve and diagnose tools, the benchmarks, the test session); call `configure` first thing in ``main``,
before any JAX computation (XLA reads its flags and environment when the first backend starts, not when ``jax``
is imported).

* The XLA:CPU settings MJX programs need (`envs.xla_cpu.configure_cpu`): the CPU scheduler flag, one host
  device unless asked for more, and an intra-op pool of devices + cores threads (``PJRT_NPROC``, the two-device deadlock fix
  of docs/architecture.md).
* The persistent compilation cache, so that a second run of the same program skips its compilation.

The CPU settings are defined in ``envs`` rather than here because ``envs`` never imports ``mee_jax`` (the layer
rule) and the environments' own command line, ``python -m envs.show``, needs them as well; this module builds
on them, so that every entry point of the product configures XLA through one call.
"""

from __future__ import annotations

import pathlib

from envs.xla_cpu import configure_cpu

# Cache every program, however quick its compile: a warm start of train.py or eval.py compiles a few hundred
# small ones besides the big step and rollout. With JAX's 1 s threshold a warm start took 53 s (train.py) and
# 54 s (eval.py) on 2 busy cores; with 0 it took 35 s and 36 s (bench/results/startup_cpu.md).
MIN_CACHED_COMPILE_SECONDS = 0.0


def configure(compilation_cache: str | pathlib.Path | None = None, host_devices: int | None = None) -> None:
    """Sets the XLA:CPU flags and pool size (keeping any the user set) and, if given, the compilation cache
    directory.

    ``host_devices``: XLA CPU devices (default: one; a device count already in ``XLA_FLAGS`` wins).
    """
    configure_cpu(host_devices)
    if compilation_cache is not None:
        import jax

        jax.config.update("jax_compilation_cache_dir", str(compilation_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_CACHED_COMPILE_SECONDS)
