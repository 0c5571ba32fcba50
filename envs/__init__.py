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

from envs.bridge_env import BridgeEnv
from envs.core import Env, State
from envs.suites import SUITES as _SUITE_SPECS
from envs.suites import bridge as _bridge
from envs.suites.base import SuiteSpec

# The LIBERO-style suites (floating gripper, `envs.core.Env`) and Bridge (the WidowX-like arm, `envs.bridge_env`).
SUITES: tuple[str, ...] = (*_SUITE_SPECS, "bridge")


def make(suite: str, *, image_size: int = 64, render: bool = True, training_tasks: bool = False) -> Env:
    """The environment of ``suite`` (one of `SUITES`); ``render=False`` skips the cameras (black images).
    ``training_tasks``: with the tasks its datasets hold (`suite_spec`), as the dataset builder makes it."""
    spec = suite_spec(suite, training_tasks=training_tasks)
    return _env_class(suite)(spec, image_size=image_size, render=render)


def _env_class(suite: str) -> type[Env]:
    """The environment class of ``suite``: Bridge's arm, or the floating gripper of the LIBERO-style suites."""
    return BridgeEnv if suite == "bridge" else Env


def suite_cameras(suite: str) -> tuple[str, ...]:
    """The observation keys of the cameras of ``suite``'s environment, without building it: ``("image",
    "wrist_image")`` (agent view and wrist) for the LIBERO-style suites, ``("image",)`` for Bridge (one
    third-person camera). Its datasets store these cameras and its image policies encode them."""
    suite_spec(suite)  # an unknown suite is an error naming the suites
    return tuple(_env_class(suite).camera_names)


def suite_spec(suite: str, *, training_tasks: bool = False) -> SuiteSpec:
    """The definition of ``suite`` (one of `SUITES`): its tasks, time limit and scene, without building its
    environment. ``training_tasks``: the definition its datasets are built from, which for Bridge adds
    distractor tasks after the four evaluated ones, in a long-tailed mix (`envs.suites.bridge.TRAINING_SUITE`);
    the other suites train on the tasks they evaluate."""
    if suite == "bridge":
        return _bridge.TRAINING_SUITE if training_tasks else _bridge.SUITE
    if suite not in _SUITE_SPECS:
        raise ValueError(f"unknown suite {suite!r}; choose from {SUITES}")
    return _SUITE_SPECS[suite]


def suite_instructions(suite: str) -> list[str]:
    """The suite's instructions; the list index is the task id."""
    return suite_spec(suite).instructions


__all__ = ["SUITES", "Env", "State", "make", "suite_cameras", "suite_instructions", "suite_spec"]
