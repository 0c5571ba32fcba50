"""LIBERO's success predicates as pure functions of positions and a contact flag, plus contact extraction.

LIBERO (``libero/envs/predicates``, ``object_states``): ``On(a, b)`` holds when a is in contact with b, a's
origin is above b's, and their horizontal distance is under 3 cm; ``In(a, region)`` holds when a's origin lies
inside the container's region box and a is in contact with the container.

The predicates take plain arrays so they can be unit-tested on hand-built states; ``bodies_in_contact`` reads the
contact list of an MJX ``Data``; ``goal_holds`` evaluates one goal of a task from the suite's tables.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs.suites.base import AT, CLOSE, IN, NO_GOAL, ON, OPEN, TURN_OFF, TURN_ON
from envs.tables import SuiteTables

ON_XY_TOLERANCE = 0.03
# A contact "touches" when the geoms' signed distance is below this (resting contacts sit at about −1e-4 m).
TOUCH_DISTANCE = 1e-3


def on(subject_position: jax.Array, support_position: jax.Array, in_contact: jax.Array) -> jax.Array:
    """On(subject, support): (3,), (3,), bool -> bool."""
    above = subject_position[2] > support_position[2]
    centred = jnp.linalg.norm(subject_position[:2] - support_position[:2]) < ON_XY_TOLERANCE
    return in_contact & above & centred


def inside(subject_position: jax.Array, region_centre: jax.Array, region_rotation: jax.Array,
           region_half: jax.Array, in_contact: jax.Array) -> jax.Array:
    """In(subject, region): positions (3,), region rotation (3, 3) (world from region frame), half extents (3,)."""
    local = region_rotation.T @ (subject_position - region_centre)
    return in_contact & jnp.all(jnp.abs(local) <= region_half)


def bodies_in_contact(data: mjx.Data, geom_body: np.ndarray, body_a: jax.Array, body_b: jax.Array) -> jax.Array:
    """Whether any geom of body_a touches any geom of body_b (bool scalar); ``geom_body`` = model.geom_bodyid."""
    contact = data._impl.contact
    if contact.dist.shape[0] == 0:
        return jnp.zeros((), bool)
    bodies = jnp.asarray(geom_body)[contact.geom]  # (C, 2)
    pair = ((bodies[:, 0] == body_a) & (bodies[:, 1] == body_b)) | ((bodies[:, 0] == body_b) & (bodies[:, 1] == body_a))
    return jnp.any(pair & (contact.dist < TOUCH_DISTANCE))


# Joint-threshold predicates (LIBERO's ``Open``/``Close`` on drawers and doors, ``TurnOn``/``TurnOff`` on knobs).
# Every articulation's lower limit is its closed / off position.
OPEN_FRACTION = 0.6  # Open: at least this fraction of the joint's range from closed
CLOSE_FRACTION = 0.05  # Close: at most this fraction of the range from closed
TURN_ON_ANGLE = 0.5  # TurnOn: the knob turned at least this far (rad) from off
TURN_OFF_ANGLE = 0.1  # TurnOff: at most this far


def joint_fraction(q: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """How far a joint is across its range: 0 at ``lower`` (closed), 1 at ``upper``."""
    return (q - lower) / (upper - lower)


def opened(q: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    return joint_fraction(q, lower, upper) >= OPEN_FRACTION


def closed(q: jax.Array, lower: jax.Array, upper: jax.Array) -> jax.Array:
    return joint_fraction(q, lower, upper) <= CLOSE_FRACTION


def turned_on(q: jax.Array, lower: jax.Array) -> jax.Array:
    return q - lower >= TURN_ON_ANGLE


def turned_off(q: jax.Array, lower: jax.Array) -> jax.Array:
    return q - lower <= TURN_OFF_ANGLE


def goal_holds(tables: SuiteTables, data: mjx.Data, task_id: jax.Array, goal: int) -> jax.Array:
    """Whether goal ``goal`` of task ``task_id`` (int32 scalar, may be traced) holds in ``data`` (bool scalar).
    Padding goals (``NO_GOAL``) always hold; the joint kinds exist only in suites with articulations."""
    row = tables.goals.at(task_id, goal)
    subject, target = row.subject_body, row.target_body
    in_contact = bodies_in_contact(data, tables.geom_body, subject, target)
    subject_position, target_position = data.xpos[subject], data.xpos[target]
    target_rotation = data.xmat[target]
    region_centre = target_position + target_rotation @ row.region_centre
    region_half = row.region_half
    satisfied = {
        ON: on(subject_position, target_position, in_contact),
        IN: inside(subject_position, region_centre, target_rotation, region_half, in_contact),
        AT: inside(subject_position, region_centre, target_rotation, region_half, True),
    }
    if tables.num_joints:
        joint = tables.joints.at(row.subject)  # the subject of a joint kind is an articulation index
        q = data.qpos[joint.qpos_adr]
        satisfied |= {
            OPEN: opened(q, joint.lower, joint.upper),
            CLOSE: closed(q, joint.lower, joint.upper),
            TURN_ON: turned_on(q, joint.lower),
            TURN_OFF: turned_off(q, joint.lower),
        }
    return jnp.select([row.kind == k for k in satisfied], list(satisfied.values()), row.kind == NO_GOAL)
