"""What a task suite is, as data: a scene, a layout sampler, and per-task goal/expert tables.

One suite = one MJCF model shared by all its tasks (objects a task does not use are parked out of view), so a
single compiled env, rollout and expert serve every task; the task id indexes the tables below inside jit.

* ``objects``: the free bodies (things the gripper moves), each with how to grasp it.
* ``fixtures``: bodies that do not move during an episode (plates, baskets, cabinets). They are *mocap* bodies,
  so the layout sampler can place them per episode at no simulation cost; physically they are immovable.
* ``tasks``: for each task, its instruction and goal: ``On(subject, target)`` or ``In(subject, target's region)``.
  The ``place_height`` says how high above the target body's origin the subject's bottom should be released.
* ``sample_layout(rng, task_id) -> Layout``: a pure JAX function.

Later suites (Goal, Long) extend ``Goal`` with more predicate kinds (joint thresholds for drawers and knobs) and
more than one predicate per task; the env and the predicate evaluator already treat goals as tables.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax

ON, IN = 0, 1

GRASP_CENTRE, GRASP_RIM = 0, 1


@dataclasses.dataclass(frozen=True)
class FreeObject:
    """A free body.

    ``grasp_kind``: ``GRASP_CENTRE`` closes the fingers across the body centre along local axis ``grasp_axis``;
    ``GRASP_RIM`` closes them across a wall of a bowl rim at radius ``grasp_radius``.
    ``grasp_height``: TCP height above the body origin when grasping. ``bottom``: body origin height above the
    object's lowest point.
    """

    name: str
    xml: str
    grasp_kind: int
    grasp_height: float
    bottom: float
    grasp_axis: int = 0
    grasp_radius: float = 0.0
    rim_segments: int = 1


@dataclasses.dataclass(frozen=True)
class Fixture:
    """A static (mocap) body; ``region_centre``/``region_half`` (body frame) define its ``In`` region if any."""

    name: str
    xml: str
    region_centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    region_half: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class Goal:
    """``kind``(subject, target): subject is an object name, target an object or fixture name."""

    kind: int
    subject: str
    target: str
    place_height: float


@dataclasses.dataclass(frozen=True)
class Task:
    instruction: str
    goal: Goal


class Layout(NamedTuple):
    """An episode's initial placement. Shapes: O objects, F fixtures."""

    object_position: jax.Array  # (O, 3) body origin
    object_yaw: jax.Array  # (O,)
    fixture_position: jax.Array  # (F, 3)


@dataclasses.dataclass(frozen=True)
class SuiteSpec:
    name: str
    max_steps: int
    static_xml: str
    fixtures: tuple[Fixture, ...]
    objects: tuple[FreeObject, ...]
    tasks: tuple[Task, ...]
    sample_layout: Callable[[jax.Array, jax.Array], Layout]

    @property
    def instructions(self) -> list[str]:
        return [task.instruction for task in self.tasks]
