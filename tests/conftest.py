"""Test-session setup that must happen before JAX is imported anywhere.

* Four fake host devices, so data-parallel code (pmap / shard_map) is tested on a CPU.
* The XLA CPU scheduler flag without which some MJX programs hang on small CPUs (see DESIGN.md).
"""

import os

_FLAGS = (
    "--xla_force_host_platform_device_count=4",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *_FLAGS]).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
