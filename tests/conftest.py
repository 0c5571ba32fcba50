"""Test-session setup that must happen before JAX is imported anywhere.

* Four fake host devices, so data-parallel code (pmap / shard_map) is tested on a CPU.
* The XLA CPU scheduler flag without which some MJX programs hang on small CPUs (see docs/architecture.md).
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

import gc  # noqa: E402  (JAX must see the flags above first)

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program when a test module ends.

    Each program XLA's CPU backend compiles keeps a few memory mappings alive for as long as JAX caches it. The
    whole suite compiles thousands, which passed the kernel's limit of 65,530 mappings per process
    (``vm.max_map_count``) at about 93% of the run, and XLA aborted inside the next compile. A module's programs
    are rarely reused by the next module, so clearing the caches costs little.
    """
    yield
    jax.clear_caches()
    gc.collect()
