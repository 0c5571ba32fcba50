"""Vectorised MuJoCo-MJX tabletop manipulation environments with LIBERO-style task suites.

    env = envs.make("spatial")                 # one compiled env serves all 10 tasks of the suite
    state = env.reset(jax.random.PRNGKey(0), task_id=3)
    state = env.step(state, action)            # action: (7,) in [-1, 1]
"""

from __future__ import annotations

import contextlib
import io

# mujoco-mjx prints a line about each optional Warp package it fails to import, when first imported; a user of
# the environments should see only their own output.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

from envs.core import Env, State
from envs.suites import SUITES as _SUITE_SPECS

SUITES: tuple[str, ...] = tuple(_SUITE_SPECS)


def make(suite: str, *, image_size: int = 64, render: bool = True) -> Env:
    """The environment of ``suite`` (one of `SUITES`); ``render=False`` skips the cameras (black images)."""
    if suite not in _SUITE_SPECS:
        raise ValueError(f"unknown suite {suite!r}; choose from {SUITES}")
    return Env(_SUITE_SPECS[suite], image_size=image_size, render=render)


def suite_instructions(suite: str) -> list[str]:
    """The suite's instructions; the list index is the task id."""
    return _SUITE_SPECS[suite].instructions


__all__ = ["SUITES", "Env", "State", "make", "suite_instructions"]
