"""A suite's lookup tables: its goals, objects, grasps and joints as arrays, built once from its description.

The suite description (`envs.suites.base.SuiteSpec`) names things; inside jit the environment, the success
predicates and the scripted expert need them as numbers indexed by traced ids (the task id, the expert's stage,
a goal's subject). `build_tables` turns the description and the compiled MuJoCo model into those arrays once,
into one frozen pytree (`SuiteTables`) that all three read, so no second copy of the translation can drift.

Shapes: T tasks, G goals per task (the most of any task; shorter tasks are padded with ``NO_GOAL``), O free
objects, F fixtures, A articulations (every fixture's joints, in fixture order). The leaves are NumPy arrays
(no JAX array is made at import or build time); a table's ``at(index)`` gathers one row of every field as JAX
arrays, which is how jitted code reads them with traced indices.
"""

from __future__ import annotations

import dataclasses
from typing import Self, TypeVar

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.suites.base import (
    AT,
    IN,
    JOINT_KINDS,
    NO_GOAL,
    Contact,
    Goal,
    GraspKind,
    SuiteSpec,
    placement_joints,
)

_Table = TypeVar("_Table")


def _pytree(cls: type[_Table]) -> type[_Table]:
    """A frozen dataclass whose fields are all pytree leaves (or sub-tables). ``eq=False``: tables compare and
    hash by identity (their fields are arrays)."""
    cls = dataclasses.dataclass(frozen=True, eq=False)(cls)
    return jax.tree_util.register_dataclass(cls, data_fields=[f.name for f in dataclasses.fields(cls)],
                                            meta_fields=[])


class _Rows:
    """Row access for a table whose fields share leading axes."""

    def at(self, *index) -> Self:
        """The same table with every field indexed by ``index`` (e.g. ``goals.at(task, stage)``), as JAX arrays."""
        return jax.tree.map(lambda field: jnp.asarray(field)[index], self)


@_pytree
class GoalTable(_Rows):
    """Every task's goals, (T, G, ...). Padding goals have ``kind == NO_GOAL`` and zeros elsewhere."""

    kind: np.ndarray  # (T, G) int32 GoalKind, or NO_GOAL
    primitive: np.ndarray  # (T, G) int32 Primitive that achieves the goal
    subject: np.ndarray  # (T, G) int32 object index, or articulation index for joint kinds
    subject_body: np.ndarray  # (T, G) int32 body id of the subject (an articulation's moving body)
    target_body: np.ndarray  # (T, G) int32 body id of the target (a region's body for In/At; 0 if none)
    place_height: np.ndarray  # (T, G) float32 subject bottom above the target body's origin when released
    place_offset: np.ndarray  # (T, G, 3) float32 placement offset in the target frame (z = 0)
    entry: np.ndarray  # (T, G, 3) float32 entry point in the target frame (zeros without one)
    has_entry: np.ndarray  # (T, G) bool: the subject is carried in horizontally from ``entry``
    region_centre: np.ndarray  # (T, G, 3) float32 region centre in the target frame (zeros unless In/At)
    region_half: np.ndarray  # (T, G, 3) float32 region half extents (zeros unless In/At)


@_pytree
class ObjectTable(_Rows):
    """The free objects, (O, ...), in the suite's object order."""

    body: np.ndarray  # (O,) int32 body id
    qpos_adr: np.ndarray  # (O,) int32 address of the free joint's 7 qpos
    bottom: np.ndarray  # (O,) float32 body origin height above the object's lowest point
    push_half_width: np.ndarray  # (O,) float32 half width of the collision footprint, for pushes


@_pytree
class GraspTable(_Rows):
    """How the expert grasps each free object, (O,) (see `envs.suites.base.FreeObject`)."""

    kind: np.ndarray  # (O,) int32 GraspKind
    height: np.ndarray  # (O,) float32 TCP height above the body origin when grasping
    axis: np.ndarray  # (O,) int32 local axis the fingers close along (centre grasps)
    radius: np.ndarray  # (O,) float32 rim radius (rim grasps)
    rim_segments: np.ndarray  # (O,) float32 rotational symmetry of the rim (its wall segments)


@_pytree
class ContactTable(_Rows):
    """One side (opening or closing) of every articulation's `Contact`, (A, ...), in the moving body's frame."""

    point: np.ndarray  # (A, 3) float32 where the TCP starts the push
    direction: np.ndarray  # (A, 3) float32 unit push direction
    back_off: np.ndarray  # (A,) float32 how far the TCP backs off against the direction after the push


@_pytree
class JointTable(_Rows):
    """The articulations, (A, ...), in fixture order."""

    qpos_adr: np.ndarray  # (A,) int32 address of the joint's qpos
    body: np.ndarray  # (A,) int32 body id of the moving part
    lower: np.ndarray  # (A,) float32 closed / off position
    upper: np.ndarray  # (A,) float32
    placement_qpos_adr: np.ndarray  # (A, 2) int32 the moving part's placement slides (x, y)
    placement_fixture: np.ndarray  # (A,) int32 index of the fixture whose position they take at reset
    opening: ContactTable  # how the expert increases the joint
    closing: ContactTable  # how the expert decreases it


@dataclasses.dataclass(frozen=True)
class HandIndices:
    """Where the gripper lives in the model (Python ints: they slice arrays and stay static under jit)."""

    body: int  # the gripper body (its origin is the TCP)
    mocap: int  # its mocap target's index in ``mocap_pos`` (-1 for an arm: it has none)
    qpos_adr: int  # address of the gripper's free joint (7 qpos) (-1 for an arm: it has none)
    finger_qpos_adr: tuple[int, int]  # left and right finger slides


@_pytree
class SuiteTables:
    """Everything jitted code looks up about a suite, built once by `build_tables`."""

    goals: GoalTable  # (T, G, ...)
    goal_count: np.ndarray  # (T,) int32 real (non-padding) goals of each task
    objects: ObjectTable  # (O, ...)
    grasps: GraspTable  # (O, ...)
    joints: JointTable  # (A, ...)
    fixture_mocap: np.ndarray  # (F,) int32 each fixture's index in ``mocap_pos``
    geom_body: np.ndarray  # (ngeom,) int32 body id of every geom (``model.geom_bodyid``)
    hand: HandIndices

    @property
    def num_goals(self) -> int:
        """G, the goals per task in the tables (padding included)."""
        return self.goals.kind.shape[1]

    @property
    def num_joints(self) -> int:
        """A, the articulations (0 in suites without articulated fixtures)."""
        return self.joints.qpos_adr.shape[0]


# HandIndices has no array fields: all of it is static pytree metadata.
jax.tree_util.register_dataclass(HandIndices, data_fields=[], meta_fields=["body", "mocap", "qpos_adr",
                                                                           "finger_qpos_adr"])


class _Names:
    """Name -> id lookups in a compiled model."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model

    def body(self, name: str) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)

    def qpos_adr(self, joint: str) -> int:
        return int(self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def build_tables(suite: SuiteSpec, model: mujoco.MjModel, hand: HandIndices | None = None) -> SuiteTables:
    """The tables of ``suite`` in ``model`` (the MJCF the env assembled from it). ``hand``: where the robot's hand
    is; by default the floating gripper's (`envs.robot`: bodies ``gripper``, ``gripper_target``)."""
    names = _Names(model)
    joints = _joint_table(suite, names)
    goals = _goal_table(suite, names, joints)
    return SuiteTables(
        goals=goals,
        goal_count=(goals.kind != NO_GOAL).sum(axis=1).astype(np.int32),
        objects=_object_table(suite, names),
        grasps=_grasp_table(suite),
        joints=joints,
        fixture_mocap=np.array([model.body_mocapid[names.body(f.name)] for f in suite.fixtures], np.int32),
        geom_body=model.geom_bodyid.copy(),
        hand=hand or HandIndices(
            body=names.body("gripper"),
            mocap=int(model.body_mocapid[names.body("gripper_target")]),
            qpos_adr=names.qpos_adr("gripper_joint"),
            finger_qpos_adr=(names.qpos_adr("finger_left"), names.qpos_adr("finger_right"))),
    )


def _object_table(suite: SuiteSpec, names: _Names) -> ObjectTable:
    objects = suite.objects
    return ObjectTable(
        body=np.array([names.body(o.name) for o in objects], np.int32),
        qpos_adr=np.array([names.qpos_adr(f"{o.name}_joint") for o in objects], np.int32),
        bottom=np.array([o.bottom for o in objects], np.float32),
        push_half_width=np.array([o.push_half_width for o in objects], np.float32),
    )


def _grasp_table(suite: SuiteSpec) -> GraspTable:
    objects = suite.objects
    return GraspTable(
        kind=np.array([GraspKind(o.grasp_kind) for o in objects], np.int32),
        height=np.array([o.grasp_height for o in objects], np.float32),
        axis=np.array([o.grasp_axis for o in objects], np.int32),
        radius=np.array([o.grasp_radius for o in objects], np.float32),
        rim_segments=np.array([o.rim_segments for o in objects], np.float32),
    )


def _contact_table(contacts: list[Contact]) -> ContactTable:
    return ContactTable(
        point=np.array([c.point for c in contacts], np.float32).reshape(-1, 3),
        direction=np.array([c.direction for c in contacts], np.float32).reshape(-1, 3),
        back_off=np.array([c.back_off for c in contacts], np.float32),
    )


def _joint_table(suite: SuiteSpec, names: _Names) -> JointTable:
    articulations = suite.articulations
    return JointTable(
        qpos_adr=np.array([names.qpos_adr(a.joint) for a in articulations], np.int32),
        body=np.array([names.body(a.body) for a in articulations], np.int32),
        lower=np.array([a.lower for a in articulations], np.float32),
        upper=np.array([a.upper for a in articulations], np.float32),
        # Each moving part's placement joints take its fixture's position at reset (see envs.suites.kitchen).
        placement_qpos_adr=np.array([[names.qpos_adr(j) for j in placement_joints(a.body)] for a in articulations],
                                    np.int32).reshape(-1, 2),
        placement_fixture=np.array([k for k, f in enumerate(suite.fixtures) for _ in f.articulations], np.int32),
        opening=_contact_table([a.opening for a in articulations]),
        closing=_contact_table([a.closing for a in articulations]),
    )


def _goal_table(suite: SuiteSpec, names: _Names, joints: JointTable) -> GoalTable:
    object_index = {o.name: i for i, o in enumerate(suite.objects)}
    joint_index = {a.joint: i for i, a in enumerate(suite.articulations)}
    regions = suite.regions
    num_goals = max(len(task.goals) for task in suite.tasks)
    zeros3 = (0.0, 0.0, 0.0)

    def table(field, padding, dtype) -> np.ndarray:
        rows = [[field(g) for g in task.goals] + [padding] * (num_goals - len(task.goals)) for task in suite.tasks]
        return np.array(rows, dtype)

    def is_joint(g: Goal) -> bool:
        return g.kind in JOINT_KINDS

    def region(g: Goal):
        return regions[g.target] if g.kind in (IN, AT) else None

    def subject(g: Goal) -> int:
        return joint_index[g.subject] if is_joint(g) else object_index[g.subject]

    def subject_body(g: Goal) -> int:
        return joints.body[joint_index[g.subject]] if is_joint(g) else names.body(g.subject)

    def target_body(g: Goal) -> int:
        return names.body(region(g).body) if region(g) else names.body(g.target) if g.target else 0

    return GoalTable(
        kind=table(lambda g: g.kind, NO_GOAL, np.int32),
        primitive=table(lambda g: g.primitive, 0, np.int32),
        subject=table(subject, 0, np.int32),
        subject_body=table(subject_body, 0, np.int32),
        target_body=table(target_body, 0, np.int32),
        place_height=table(lambda g: g.place_height, 0.0, np.float32),
        place_offset=table(lambda g: (*g.place_offset, 0.0), zeros3, np.float32),
        entry=table(lambda g: g.entry or zeros3, zeros3, np.float32),
        has_entry=table(lambda g: g.entry is not None, False, bool),
        region_centre=table(lambda g: region(g).centre if region(g) else zeros3, zeros3, np.float32),
        region_half=table(lambda g: region(g).half if region(g) else zeros3, zeros3, np.float32),
    )
