"""Importing the project must not start JAX's backend; the console scripts run the entry points.

The entry points set their XLA flags (the CPU scheduler flag without which some MJX programs hang, the host
device count) in ``mee_jax.platform.configure`` after their imports. XLA reads the flags when the backend
starts, so a module that computes a jnp array at import time silently drops them: ``eval.py`` then ran on one
CPU device without the scheduler flag. This imports every module and the two scripts in a fresh process, then
sets a device count and checks that JAX still honours it.
"""

import os
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]

_PROGRAM = """
import importlib, importlib.util, os, pkgutil, sys
import envs, mee_jax
names = []
for package in (mee_jax, envs):
    for module in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
        names.append(module.name)
for name in sorted(names):
    importlib.import_module(name)
for script in ("train.py", "eval.py"):
    spec = importlib.util.spec_from_file_location("script_" + script[:-3], script)
    spec.loader.exec_module(importlib.util.module_from_spec(spec))
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"
import jax
print(len(names), jax.device_count())
"""


def test_importing_every_module_leaves_the_xla_flags_to_the_entry_point():
    env = {key: value for key, value in os.environ.items() if key != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    result = subprocess.run([sys.executable, "-c", _PROGRAM], cwd=REPO, env=env, capture_output=True, text=True,
                            check=False, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    modules, devices = result.stdout.split()[-2:]
    assert int(modules) > 50  # the walk found the packages' modules
    assert devices == "3", "a module started the JAX backend at import time, before the entry point's flags"


def test_console_scripts_name_the_entry_points_of_the_scripts():
    import importlib
    import tomllib

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"mee-jax-train", "mee-jax-eval", "mee-jax-study"} <= set(scripts)
    for target in scripts.values():
        module, function = target.split(":")
        assert callable(getattr(importlib.import_module(module), function)), target
    # train.py and eval.py run the same functions as the console scripts.
    for script, target in (("train.py", scripts["mee-jax-train"]), ("eval.py", scripts["mee-jax-eval"])):
        assert f"from {target.split(':')[0]} import main" in (REPO / script).read_text()


def test_importing_the_environments_prints_nothing():
    """mujoco-mjx prints a line for each optional Warp package it cannot import; the product silences them."""
    result = subprocess.run([sys.executable, "-c", "import envs, mee_jax.cli.train, mee_jax.cli.evaluate"],
                            cwd=REPO, capture_output=True, text=True, check=False, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout == ""
    assert "warp" not in result.stderr
