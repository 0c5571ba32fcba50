"""Test-session setup that must happen before JAX is imported anywhere.

* Four fake host devices, so data-parallel code (pmap / shard_map) is tested on a CPU.
* The XLA CPU scheduler flag without which some MJX programs hang on small CPUs (see DESIGN.md).
"""

import os
import tempfile

_FLAGS = (
    "--xla_force_host_platform_device_count=4",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *_FLAGS]).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Identical programs compiled again (each train() run, the killed-and-resumed subprocess) load from this cache.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="mee_jax_test_jax_cache_"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
