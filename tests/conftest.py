"""Test-session setup that must happen before JAX starts a backend.

* One temporary root for the whole session, removed when the session ends (see `_session_tmp_root`).
* The entry points' XLA settings (`mee_jax.platform.configure`: the scheduler flag and the intra-op pool size
  without which MJX programs can hang on small CPUs, docs/architecture.md), with four fake host devices, so
  data-parallel code (pmap / shard_map) is tested on a CPU.
* A persistent compilation cache in that root, shared by the pytest-xdist workers and the tests' subprocesses.
* Fixtures several modules share: ``spatial``, ``goal_env`` and ``long_env``, suites without cameras (a module
  that needs other settings defines its own fixture of that name, which wins).
"""

import contextlib
import os
import shutil
import tempfile

# pytest-xdist sets this in a worker before the worker imports this file; it is absent in the controller process
# and in a run without workers (-n 0, -p no:xdist).
_IS_XDIST_WORKER = "PYTEST_XDIST_WORKER" in os.environ
_ROOT_VARIABLE = "MEE_JAX_TEST_TMPDIR"


def _session_tmp_root() -> tuple[str, bool]:
    """The session's temporary root, and whether this process made it (and so removes it when the session ends).

    Everything that asks `tempfile` for a place lands in it: pytest's ``tmp_path`` (the controller picks the base
    directory for every worker), the compilation cache below, and the empty ``tmp*tfds`` directory that
    tensorflow-datasets makes each time a builder is constructed (``DatasetInfo.initialize_from_bucket``; about a
    thousand a run). The controller makes it before it starts the workers, which inherit ``TMPDIR`` and the
    variable naming the root, as does every subprocess a test starts. So one ``rmtree`` in the controller, after
    the workers have stopped, leaves nothing in /tmp. To keep a failed test's files, pass ``--basetemp=DIR``.
    """
    if _IS_XDIST_WORKER and os.environ.get(_ROOT_VARIABLE):
        return os.environ[_ROOT_VARIABLE], False
    root = tempfile.mkdtemp(prefix="mee_jax_tests_")
    os.environ[_ROOT_VARIABLE] = root
    return root, True


_TMP_ROOT, _OWNS_TMP_ROOT = _session_tmp_root()
os.environ["TMPDIR"] = _TMP_ROOT
tempfile.tempdir = _TMP_ROOT  # `tempfile` may have read TMPDIR already

# The entry points' XLA settings (mee_jax.platform), with 4 host devices whatever the cores.
from mee_jax import platform

platform.configure(host_devices=4)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# Identical programs compiled again (each train() run, the killed-and-resumed subprocess, the same MJX suite in
# several modules) load from this cache. The workers share it: most of what one compiles, the other compiles too.
# JAX writes an entry in place (no lock unless jax_compilation_cache_max_size is set), so a worker can read an
# entry the other is still writing; zlib then reports a truncated stream, and JAX warns and compiles the program
# itself (jax_raise_persistent_cache_errors is off). A half-written entry is never loaded as a program.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(_TMP_ROOT, "jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

# JAX must see the flags above first, so these imports come after them.
import gc

import jax
import pytest

import envs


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


@contextlib.contextmanager
def _without_most_optimisations():
    previous = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", previous)


@pytest.fixture(scope="module")
def fast_compiles():
    """Compiles the module's programs without most XLA optimisations (much faster compiles, slower programs):
    for modules that check shapes and values of many small models. Use with
    ``pytestmark = pytest.mark.usefixtures("fast_compiles")``."""
    with _without_most_optimisations():
        yield


@pytest.fixture
def fast_compile():
    """``fast_compiles`` for one test: for a test whose MJX programs take a minute to compile and run a few
    control steps (an MJX program compiles about a third faster unoptimised on a small CPU; a long rollout runs
    slower)."""
    with _without_most_optimisations():
        yield


def _suite_without_cameras(suite: str, name: str):
    """A fixture ``name``: the ``suite`` env built with ``render=False`` (no camera programs), once per module."""

    @pytest.fixture(scope="module", name=name)
    def env():
        return envs.make(suite, render=False)

    return env


spatial = _suite_without_cameras("spatial", "spatial")
goal_env = _suite_without_cameras("goal", "goal_env")
long_env = _suite_without_cameras("long", "long_env")


def pytest_unconfigure(config):
    """Remove the session's temporary root: in the process that made it, after the workers (if any) have stopped."""
    if _OWNS_TMP_ROOT:
        shutil.rmtree(_TMP_ROOT, ignore_errors=True)
