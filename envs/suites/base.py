"""What a task suite is, as data: a scene, a layout sampler, and per-task goal/expert tables.

One suite = one MJCF model shared by all its tasks (objects a task does not use are parked out of view), so a
single compiled env, rollout and expert serve every task; the task id indexes the tables below inside jit.

* ``objects``: the free bodies (things the gripper moves), each with how to grasp it.
* ``fixtures``: bodies that do not move as a whole during an episode (plates, baskets, cabinets). They are
  *mocap* bodies, so the layout sampler can place them per episode at no simulation cost; physically they are
  immovable. A fixture may have *articulations*: child bodies on a slide or hinge joint (drawers, doors, knobs)
  that the gripper pushes or pulls, and named *regions* (boxes in one of its bodies' frames) for ``In``/``At``.
* ``tasks``: for each task, its instruction and goal: a conjunction of one or more predicates (`Goal`), in the
  order the expert achieves them (each goal is one expert primitive: pick-and-place, push, or joint actuation).
* ``sample_layout(rng, task_id) -> Layout``: a pure JAX function.

Predicate kinds (LIBERO's, ``libero/envs/predicates``): ``On(subject, target)`` and ``In(subject, region)`` as in
`envs.predicates`; ``At(subject, region)`` is ``In`` without the contact (a region of the table, e.g. "the front
of the stove"); ``Open``/``Close``/``TurnOn``/``TurnOff(articulation)`` are joint thresholds.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from typing import NamedTuple

import jax

from envs import scene


class GoalKind(enum.IntEnum):
    """A goal's predicate (module docstring); stored as int32 in the env's (tasks, goals) ``goal_kind`` table."""

    ON = 0
    IN = 1
    AT = 2
    OPEN = 3
    CLOSE = 4
    TURN_ON = 5
    TURN_OFF = 6


class GraspKind(enum.IntEnum):
    """How the expert grasps a free object (`FreeObject`)."""

    CENTRE = 0
    RIM = 1


class Primitive(enum.IntEnum):
    """The expert primitive that achieves a goal (`envs.experts`)."""

    PICK_PLACE = 0
    PUSH = 1
    ACTUATE = 2


# The names the suites and the env compare against.
ON, IN, AT, OPEN, CLOSE, TURN_ON, TURN_OFF = GoalKind
JOINT_KINDS = (OPEN, CLOSE, TURN_ON, TURN_OFF)
NO_GOAL = -1  # padding in the (tasks, goals) tables: always satisfied
GRASP_CENTRE, GRASP_RIM = GraspKind
PICK_PLACE, PUSH, ACTUATE = Primitive


@dataclasses.dataclass(frozen=True)
class FreeObject:
    """A free body.

    ``grasp_kind``: ``GRASP_CENTRE`` closes the fingers across the body centre along local axis ``grasp_axis``;
    ``GRASP_RIM`` closes them across a wall of a bowl rim at radius ``grasp_radius``.
    ``grasp_height``: TCP height above the body origin when grasping. ``bottom``: body origin height above the
    object's lowest point. ``push_half_width``: half width of its collision footprint, for pushes.
    """

    name: str
    xml: str
    grasp_kind: GraspKind
    grasp_height: float
    bottom: float
    grasp_axis: int = 0
    grasp_radius: float = 0.0
    rim_segments: int = 1
    push_half_width: float = 0.0


# LIBERO's black bowl (two in Spatial, one in Goal and Long).
BOWL_RGBA = (0.09, 0.09, 0.1, 1.0)


def black_bowl(name: str, base_class: str = "object") -> FreeObject:
    """LIBERO's black bowl as a free object grasped by its rim (``base_class``: `envs.scene.bowl`'s)."""
    return FreeObject(name, scene.bowl(name, BOWL_RGBA, base_class=base_class), GRASP_RIM, grasp_height=0.038,
                      bottom=0.0, grasp_radius=scene.BOWL_RIM_RADIUS, rim_segments=scene.BOWL_RIM_SEGMENTS)


@dataclasses.dataclass(frozen=True)
class Region:
    """A box (``centre``, ``half`` extents) in the frame of body ``body``; the target of ``In``/``At`` goals."""

    name: str
    body: str
    centre: tuple[float, float, float]
    half: tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class Contact:
    """Where the expert's tool centre point starts a push (``point``) and which way it pushes (``direction``),
    both in the moving body's frame, so they follow the body as the joint moves; after the push the TCP backs off
    ``back_off`` metres from ``point`` against the direction before it rises (to clear handles above)."""

    point: tuple[float, float, float]
    direction: tuple[float, float, float]
    back_off: float = 0.0


def placement_joints(body: str) -> tuple[str, str]:
    """The names of a moving part's two placement slide joints (x, y), which the env sets to its fixture's
    position at reset (MJX does not carry a mocap body's pose to its children; see `envs.suites.kitchen`)."""
    return f"{body}_place_x", f"{body}_place_y"


@dataclasses.dataclass(frozen=True)
class Articulation:
    """A joint of a fixture: ``joint`` (MJCF joint name) moves body ``body`` over [``lower``, ``upper``]
    (metres or radians; ``lower`` is closed/off). ``opening``/``closing``: how the expert increases/decreases it."""

    joint: str
    body: str
    lower: float
    upper: float
    opening: Contact
    closing: Contact


@dataclasses.dataclass(frozen=True)
class Fixture:
    """A static (mocap) body with optional articulations and regions; ``xml`` also holds the articulations' moving
    bodies (world bodies on `placement_joints`, then on their own joint)."""

    name: str
    xml: str
    regions: tuple[Region, ...] = ()
    articulations: tuple[Articulation, ...] = ()


@dataclasses.dataclass(frozen=True)
class Goal:
    """One predicate ``kind(subject, target)``.

    ``On``/``In``/``At``: subject is an object name; target an object or fixture body (``On``) or a region name.
    Joint kinds: subject is an articulation's joint name (no target).
    ``place_height``: how high above the target body's origin the subject's bottom is released (pick-and-place).
    ``place_offset``: where in the region (its frame, x/y) the expert places the subject (two pots on one stove).
    ``entry``: for containers with a roof (a microwave), the expert carries the subject in horizontally from this
    offset (target body frame) at release height; None = from above.
    ``push``: the expert pushes the subject along the table instead of carrying it.
    """

    kind: GoalKind
    subject: str
    target: str = ""
    place_height: float = 0.0
    place_offset: tuple[float, float] = (0.0, 0.0)
    entry: tuple[float, float, float] | None = None
    push: bool = False

    @property
    def primitive(self) -> Primitive:
        if self.kind in JOINT_KINDS:
            return ACTUATE
        return PUSH if self.push else PICK_PLACE


# The gap between a released object's bottom and the surface it is placed on (m), added to that surface's height in
# the ``place_height`` of the Spatial, Goal and Long placement goals (Object's basket has its own).
PLACE_CLEARANCE = 0.012


@dataclasses.dataclass(frozen=True)
class Task:
    instruction: str
    goals: tuple[Goal, ...]


class Layout(NamedTuple):
    """An episode's initial placement. Shapes: O objects, F fixtures, A articulations (all fixtures', in order)."""

    object_position: jax.Array  # (O, 3) body origin
    object_yaw: jax.Array  # (O,)
    fixture_position: jax.Array  # (F, 3)
    joint_position: jax.Array | None = None  # (A,); None = every joint at its lower limit


@dataclasses.dataclass(frozen=True)
class SuiteSpec:
    name: str
    max_steps: int
    static_xml: str
    fixtures: tuple[Fixture, ...]
    objects: tuple[FreeObject, ...]
    tasks: tuple[Task, ...]
    sample_layout: Callable[[jax.Array, jax.Array], Layout]
    object_regions: tuple[Region, ...] = ()  # regions of free bodies (the inside of a bowl)
    # Each task's demonstrations in a dataset as a share of ``demos_per_task`` (None: every task alike).
    demo_shares: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.demo_shares is not None and (len(self.demo_shares) != len(self.tasks)
                                             or not all(0 < share <= 1 for share in self.demo_shares)):
            raise ValueError(f"suite {self.name!r}: demo_shares must give one share in (0, 1] per task "
                             f"({len(self.tasks)}), got {self.demo_shares}")

    def demos_of_task(self, task_id: int, demos_per_task: int) -> int:
        """The demonstrations of task ``task_id`` in a dataset of ``demos_per_task`` (the most frequent task's):
        its share of them, rounded, at least 2 (one to train on, one held out)."""
        if self.demo_shares is None:
            return demos_per_task
        return max(min(2, demos_per_task), round(self.demo_shares[task_id] * demos_per_task))

    @property
    def instructions(self) -> list[str]:
        return [task.instruction for task in self.tasks]

    @property
    def articulations(self) -> tuple[Articulation, ...]:
        return tuple(a for f in self.fixtures for a in f.articulations)

    @property
    def regions(self) -> dict[str, Region]:
        return {r.name: r for r in (*(r for f in self.fixtures for r in f.regions), *self.object_regions)}
