"""The scripted expert's primitives: pick-and-place, push and actuate, each one goal's state machine.

A primitive is a pure function ``(tables, carry, state) -> Command`` of one environment (unbatched): the suite's
tables (`envs.tables`), the expert's carry (which goal, the phase within the primitive, a timer) and the
environment state, whose privileged physics state (``State.data``: object, fixture and joint poses) it reads. It
returns where the tool centre point (TCP) should go this step, the finger angle and grip, a speed limit, the next
phase and whether it is finished; `envs.experts` turns that into an action and sequences the goals.

* `pick_and_place` (``On``/``In``/``At``): approach above the grasp point (aligning the finger axis), descend,
  close, lift, carry above the place point, lower, release, retreat. Containers with a roof (a microwave) are
  entered horizontally: carry to an entry point in front, go down to release height, move in, lower, release,
  withdraw the same way.
* `push` (an object along the table into an ``At`` region): the closed fingers go down behind the object and push
  it toward the region centre.
* `actuate` (``Open``/``Close``/``TurnOn``/``TurnOff``): the closed fingers go down at the articulation's contact
  point (a drawer handle, a door face, a knob's lever) and push along its direction until the joint is there.

Every target is recomputed from the current poses each step, so the primitives correct for objects that slip or
swing and follow drawers and doors as they move. If the object is lost while carrying (or the fingers slip off a
handle), the primitive starts over.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import predicates
from envs.core import State
from envs.suites.base import GRASP_RIM, OPEN, TURN_ON
from envs.tables import GoalTable, SuiteTables


class PickPlacePhase(enum.IntEnum):
    """`pick_and_place`'s phases, in order. ENTER, INSERT and WITHDRAW are skipped unless the goal has an entry."""

    APPROACH = 0  # above the grasp point at hover height, turning the finger axis to the grasp
    DESCEND = 1  # down to the grasp point
    CLOSE_FINGERS = 2  # close and wait
    LIFT = 3  # straight up to carry height
    CARRY = 4  # above the place point (or the entry point)
    ENTER = 5  # entry point at release height + ENTRY_CLEARANCE
    INSERT = 6  # horizontally into the container, over the place point
    LOWER = 7  # down to release height
    RELEASE = 8  # open and wait
    WITHDRAW = 9  # horizontally back out through the entry
    RETREAT = 10  # straight up to hover height


class PushPhase(enum.IntEnum):
    """The phases of `push` and `actuate` (one stroke of the closed fingers)."""

    APPROACH = 0  # above the contact point at hover height
    DESCEND = 1  # down to the contact point
    PUSHING = 2  # along the push direction until done
    BACK_OFF = 3  # back against the direction (to clear a handle above)
    RETREAT = 4  # straight up to hover height


# Heights and clearances (metres).
HOVER_HEIGHT = 0.30  # TCP height for moving to the grasp point
MAX_HOVER_HEIGHT = 0.6  # (an object stuck to the open fingers must not lift the hover point forever)
APPROACH_CLEARANCE = 0.10  # at least this far above the grasp point while moving horizontally
CARRY_BOTTOM_HEIGHT = 0.29  # carried objects' lowest point, clear of every fixture
ENTRY_CLEARANCE = 0.02  # carried object's bottom above its release height while moving into a container
PUSH_HEIGHT = 0.03  # TCP height when pushing objects along the table
PUSH_CLEARANCE = 0.026  # TCP behind a pushed object's face: the palm's half width + a margin
PUSH_LEAD = 0.04  # the push target runs this far ahead of the contact point
MIN_PUSH_DISTANCE = 1e-6  # floor of the object-to-goal distance when normalising the push direction

# When a phase has arrived (metres, radians).
REACH_XY_TOLERANCE = 0.01  # APPROACH: horizontal distance to the hover point
REACH_Z_TOLERANCE = 0.03  # APPROACH: height difference to the hover point
ALIGN_TOLERANCE = 0.05  # APPROACH: finger axis angle to the grasp's (pick-and-place)
GRASP_TOLERANCE = 0.006  # DESCEND: distance to the grasp point
HEIGHT_TOLERANCE = 0.02  # LIFT, and the last phase (RETREAT) finishing: height difference to its target
PLACE_XY_TOLERANCE = 0.008  # CARRY, INSERT: the object's horizontal distance to the place (or entry) point
ENTRY_TOLERANCE = 0.01  # ENTER: distance to the entry point at release height
RELEASE_HEIGHT_TOLERANCE = 0.005  # LOWER: the object's bottom above its release height
WITHDRAW_TOLERANCE = 0.015  # WITHDRAW: horizontal distance to the point in front of the entry
CONTACT_TOLERANCE = 0.008  # push DESCEND: distance to the contact point
BACK_OFF_TOLERANCE = 0.01  # push BACK_OFF: distance to the backed-off point
PUSH_TOLERANCE = 0.01  # a pushed object this close to the region centre is there
LOST_DISTANCE = 0.05  # grasp point this far from the TCP while carrying = dropped
PUSH_SLIP_DISTANCE = 0.07  # TCP this far from the (moving) contact point while pushing = slipped off
# Where the expert drives a joint before letting go: well past the predicates' thresholds (joint fraction).
OPEN_TARGET, CLOSE_TARGET = 0.92, 0.01

# Waits and time-outs (control steps; the timer counts steps since the phase began).
CLOSE_STEPS, RELEASE_STEPS = 5, 4  # closing and releasing (plus the episode's timing jitter)
SETTLE_STEPS = 2  # CARRY and INSERT last at least this long (the carried object swings)
DESCEND_TIMEOUT = 25  # DESCEND (both primitives) gives up on the last millimetres after this
LOWER_TIMEOUT = 20  # LOWER releases after this even if the object is held up
PUSH_TIMEOUT = 80  # PUSHING gives up after this
BACK_OFF_TIMEOUT = 15

# Speed limits (fraction of a full action per step).
FULL_SPEED = 1.0
PRECISE_SPEED = 0.5  # pick-and-place DESCEND, LOWER, ENTER, INSERT, WITHDRAW
CARRY_SPEED = 0.6  # pick-and-place CARRY (a rim-held bowl swings)
PUSH_DESCEND_SPEED = 0.6  # push DESCEND
PUSH_SPEED = 0.4  # push PUSHING and BACK_OFF


class ExpertCarry(NamedTuple):
    """The expert's memory: int32 scalars for one environment ((N,) each when batched)."""

    stage: jax.Array  # which goal of the task is being achieved
    phase: jax.Array  # the phase within that goal's primitive (`PickPlacePhase` or `PushPhase`)
    timer: jax.Array  # control steps since the phase (or stage) began
    jitter: jax.Array  # extra steps for this phase's close / release waits (demonstration diversity)


class Command(NamedTuple):
    """One primitive's output for this step (scalars unless noted)."""

    target: jax.Array  # (3,) TCP position to move toward
    finger_angle: jax.Array  # desired world angle of the finger axis
    align: jax.Array  # bool: turn the hand toward finger_angle
    grip: jax.Array  # bool: fingers closed
    speed_limit: jax.Array  # largest |action| of the motion dimensions
    next_phase: jax.Array  # int32 phase for the next step
    finished: jax.Array  # bool: the primitive is complete (its last phase is done)


class Hand(NamedTuple):
    """The gripper's current pose, read from ``State.data``."""

    position: jax.Array  # (3,) TCP
    quat: jax.Array  # (4,) orientation (w, x, y, z)
    finger_angle: jax.Array  # world angle of the finger axis (the gripper's local y) in the horizontal plane


def wrap_half_turn(angle: jax.Array) -> jax.Array:
    """Angle modulo π into [-π/2, π/2): a parallel gripper is symmetric under half turns."""
    return (angle + np.pi / 2) % np.pi - np.pi / 2


def hand_pose(tables: SuiteTables, state: State) -> Hand:
    """The gripper's pose in ``state``."""
    data, body = state.data, tables.hand.body
    finger_axis = data.xmat[body][:, 1]
    return Hand(data.xpos[body], data.xquat[body], jnp.arctan2(finger_axis[1], finger_axis[0]))


def current_goal(tables: SuiteTables, carry: ExpertCarry, state: State) -> GoalTable:
    """The row of the goal the expert is on (task ``state.info["task_id"]``, goal ``carry.stage``): scalars and
    (3,) vectors."""
    return tables.goals.at(state.info["task_id"], carry.stage)


# ------------------------------------------------------------------------------------------- pick and place
class _Grasp(NamedTuple):
    """Where the fingers close on the subject, from its current pose."""

    object_position: jax.Array  # (3,) body origin
    xy: jax.Array  # (2,) TCP position at the grasp
    z: jax.Array  # TCP height at the grasp
    hover_z: jax.Array  # TCP height above the grasp point while moving horizontally
    finger_angle: jax.Array  # world angle of the finger axis at the grasp
    is_rim: jax.Array  # bool: a rim grasp (radially offset from the body origin)


class _Placement(NamedTuple):
    """Where the subject goes: the place point and (for containers with a roof) the entry point, world frame."""

    place: jax.Array  # (3,) target region centre (In/At) or origin (On) + the goal's offset
    entry: jax.Array  # (3,) point in front of the container (meaningful if has_entry)
    has_entry: jax.Array  # bool
    place_bottom: jax.Array  # height of the subject's bottom when released
    object_bottom: jax.Array  # height of the subject's bottom now


def _grasp(tables: SuiteTables, subject: jax.Array, state: State) -> _Grasp:
    """The grasp point and finger-axis direction of object ``subject`` from its current pose: across the body
    centre along its grasp axis, or across the rim wall nearest to the +y side (rims have ``rim_segments``-fold
    symmetry)."""
    body = tables.objects.at(subject).body
    grasp = tables.grasps.at(subject)
    object_position, object_rotation = state.data.xpos[body], state.data.xmat[body]
    object_yaw = jnp.arctan2(object_rotation[1, 0], object_rotation[0, 0])
    segment = 2 * np.pi / grasp.rim_segments
    rim_angle = object_yaw + segment * jnp.round((np.pi / 2 - object_yaw) / segment)
    axis = object_rotation[:, grasp.axis]
    is_rim = grasp.kind == GRASP_RIM
    finger_angle = jnp.where(is_rim, rim_angle, jnp.arctan2(axis[1], axis[0]))
    xy = object_position[:2] + jnp.where(
        is_rim, grasp.radius * jnp.stack([jnp.cos(rim_angle), jnp.sin(rim_angle)]), 0.0)
    z = object_position[2] + grasp.height
    hover_z = jnp.clip(z + APPROACH_CLEARANCE, HOVER_HEIGHT, MAX_HOVER_HEIGHT)
    return _Grasp(object_position, xy, z, hover_z, finger_angle, is_rim)


def _placement(tables: SuiteTables, goal: GoalTable, object_position: jax.Array, state: State) -> _Placement:
    """The goal's place and entry points from the target's current pose; heights via the subject's lowest
    point."""
    data = state.data
    target_rotation = data.xmat[goal.target_body]
    place = data.xpos[goal.target_body] + target_rotation @ (goal.region_centre + goal.place_offset)
    entry = place + target_rotation @ goal.entry
    object_bottom = object_position[2] - tables.objects.at(goal.subject).bottom
    place_bottom = data.xpos[goal.target_body][2] + goal.place_height
    return _Placement(place, entry, goal.has_entry, place_bottom, object_bottom)


def _pick_place_targets(grasp: _Grasp, placement: _Placement, tcp: jax.Array) -> jax.Array:
    """(11, 3) TCP target of every `PickPlacePhase`. While holding, targets move the TCP by the offset that
    brings the *object* where it should be (the grasp may have slipped)."""
    place, entry, object_position = placement.place, placement.entry, grasp.object_position
    carry_xy = tcp[:2] + place[:2] - object_position[:2]
    entry_xy = tcp[:2] + entry[:2] - object_position[:2]
    carry_z = tcp[2] + CARRY_BOTTOM_HEIGHT - placement.object_bottom
    entry_z = tcp[2] + placement.place_bottom + ENTRY_CLEARANCE - placement.object_bottom
    lower_z = tcp[2] + placement.place_bottom - placement.object_bottom
    withdraw_xy = grasp.xy + entry[:2] - place[:2]

    def position(xy, z):
        return jnp.concatenate([xy, jnp.reshape(z, (1,))])

    return jnp.stack([
        position(grasp.xy, grasp.hover_z),  # APPROACH
        position(grasp.xy, grasp.z),  # DESCEND
        position(grasp.xy, grasp.z),  # CLOSE_FINGERS
        position(tcp[:2], carry_z),  # LIFT
        position(jnp.where(placement.has_entry, entry_xy, carry_xy), carry_z),  # CARRY
        position(entry_xy, entry_z),  # ENTER
        position(carry_xy, entry_z),  # INSERT
        position(carry_xy, lower_z),  # LOWER
        tcp,  # RELEASE
        position(withdraw_xy, tcp[2]),  # WITHDRAW
        position(tcp[:2], grasp.hover_z),  # RETREAT
    ])


def _pick_place_lost(grasp: _Grasp, tables: SuiteTables, subject: jax.Array, phase: jax.Array,
                     tcp: jax.Array) -> jax.Array:
    """Whether a held object (LIFT..LOWER) is no longer where the grasp holds it: radially (about the rim radius
    for rims, the centre otherwise) or vertically more than LOST_DISTANCE off."""
    holding = (phase >= PickPlacePhase.LIFT) & (phase <= PickPlacePhase.LOWER)
    grasp_row = tables.grasps.at(subject)
    radial_offset = (jnp.linalg.norm(tcp[:2] - grasp.object_position[:2])
                     - jnp.where(grasp.is_rim, grasp_row.radius, 0.0))
    vertical_offset = tcp[2] - grasp.object_position[2] - grasp_row.height
    return holding & ((jnp.abs(radial_offset) > LOST_DISTANCE) | (jnp.abs(vertical_offset) > LOST_DISTANCE))


def _pick_place_arrived(carry: ExpertCarry, error: jax.Array, yaw_error: jax.Array, grasp: _Grasp,
                        placement: _Placement) -> jax.Array:
    """Whether the current phase is done (bool; never for RETREAT, which finishes the primitive instead).
    ``error``: (3,) TCP target minus TCP; ``yaw_error``: finger angle to the grasp's."""
    phase, timer, jitter = carry.phase, carry.timer, carry.jitter
    object_xy = grasp.object_position[:2]
    carry_goal = jnp.where(placement.has_entry, placement.entry[:2], placement.place[:2])
    arrived = {
        PickPlacePhase.APPROACH: ((jnp.linalg.norm(error[:2]) < REACH_XY_TOLERANCE)
                                  & (jnp.abs(error[2]) < REACH_Z_TOLERANCE) & (jnp.abs(yaw_error) < ALIGN_TOLERANCE)),
        PickPlacePhase.DESCEND: (jnp.linalg.norm(error) < GRASP_TOLERANCE) | (timer > DESCEND_TIMEOUT),
        PickPlacePhase.CLOSE_FINGERS: timer >= CLOSE_STEPS + jitter,
        PickPlacePhase.LIFT: jnp.abs(error[2]) < HEIGHT_TOLERANCE,
        PickPlacePhase.CARRY: (jnp.linalg.norm(carry_goal - object_xy) < PLACE_XY_TOLERANCE) & (timer >= SETTLE_STEPS),
        PickPlacePhase.ENTER: jnp.linalg.norm(error) < ENTRY_TOLERANCE,
        PickPlacePhase.INSERT: ((jnp.linalg.norm(placement.place[:2] - object_xy) < PLACE_XY_TOLERANCE)
                                & (timer >= SETTLE_STEPS)),
        PickPlacePhase.LOWER: ((jnp.abs(placement.place_bottom - placement.object_bottom) < RELEASE_HEIGHT_TOLERANCE)
                               | (timer > LOWER_TIMEOUT)),
        PickPlacePhase.RELEASE: timer >= RELEASE_STEPS + jitter,
        PickPlacePhase.WITHDRAW: jnp.linalg.norm(error[:2]) < WITHDRAW_TOLERANCE,
    }
    return jnp.select([phase == p for p in arrived], list(arrived.values()), False)


def _pick_place_following(phase: jax.Array, has_entry: jax.Array) -> jax.Array:
    """The phase after ``phase``: the next one, skipping ENTER, INSERT and WITHDRAW without an entry point."""
    following = phase + 1
    skip_entry = ~has_entry & ((following == PickPlacePhase.ENTER) | (following == PickPlacePhase.INSERT))
    following = jnp.where(skip_entry, PickPlacePhase.LOWER, following)
    return jnp.where(~has_entry & (following == PickPlacePhase.WITHDRAW), PickPlacePhase.RETREAT, following)


def _pick_place_speed(phase: jax.Array) -> jax.Array:
    """Slower where precision matters and while carrying (a rim-held bowl swings)."""
    precise = ((phase == PickPlacePhase.DESCEND) | (phase == PickPlacePhase.LOWER)
               | (phase >= PickPlacePhase.ENTER) & (phase <= PickPlacePhase.INSERT) | (phase == PickPlacePhase.WITHDRAW))
    return jnp.select([precise, phase == PickPlacePhase.CARRY], [PRECISE_SPEED, CARRY_SPEED], FULL_SPEED)


def pick_and_place(tables: SuiteTables, carry: ExpertCarry, state: State) -> Command:
    """Grasp the goal's subject (an object) and release it at the goal's place point (`PickPlacePhase`).

    Fingers close from CLOSE_FINGERS to LOWER; the hand turns to the grasp's finger angle only until the grasp
    (a held object is not turned). A held object found off the grasp sends the primitive back to APPROACH.
    """
    goal = current_goal(tables, carry, state)
    hand = hand_pose(tables, state)
    tcp, phase = hand.position, carry.phase
    grasp = _grasp(tables, goal.subject, state)
    placement = _placement(tables, goal, grasp.object_position, state)
    targets = _pick_place_targets(grasp, placement, tcp)
    error = targets[phase] - tcp
    yaw_error = wrap_half_turn(grasp.finger_angle - hand.finger_angle)
    lost = _pick_place_lost(grasp, tables, goal.subject, phase, tcp)
    arrived = _pick_place_arrived(carry, error, yaw_error, grasp, placement)
    following = _pick_place_following(phase, placement.has_entry)
    next_phase = jnp.where(lost, PickPlacePhase.APPROACH, jnp.where(arrived, following, phase))
    finished = (phase == PickPlacePhase.RETREAT) & (jnp.abs(error[2]) < HEIGHT_TOLERANCE)
    return Command(targets[phase], grasp.finger_angle, phase <= PickPlacePhase.DESCEND,
                   (phase >= PickPlacePhase.CLOSE_FINGERS) & (phase <= PickPlacePhase.LOWER),
                   _pick_place_speed(phase), next_phase, finished)


# ------------------------------------------------------------------------------------------- push and actuate
class Stroke(NamedTuple):
    """One push of the closed fingers, world frame, from the current poses."""

    contact: jax.Array  # (3,) where the TCP starts the push
    direction: jax.Array  # (3,) unit push direction
    lead: jax.Array  # how far ahead of the contact point the TCP is driven while pushing
    back_off: jax.Array  # how far it backs off against the direction afterwards
    done: jax.Array  # bool: the pushed thing is where it should be


def _stroke_targets(stroke: Stroke, tcp: jax.Array) -> jax.Array:
    """(5, 3) TCP target of every `PushPhase`."""
    contact, direction = stroke.contact, stroke.direction
    return jnp.stack([
        contact.at[2].set(HOVER_HEIGHT),  # APPROACH
        contact,  # DESCEND
        contact + stroke.lead * direction,  # PUSHING
        contact - stroke.back_off * direction,  # BACK_OFF
        tcp.at[2].set(HOVER_HEIGHT),  # RETREAT
    ])


def _stroke_arrived(carry: ExpertCarry, error: jax.Array, done: jax.Array) -> jax.Array:
    """Whether the current `PushPhase` is done (never for RETREAT); ``error``: (3,) TCP target minus TCP."""
    phase, timer = carry.phase, carry.timer
    arrived = {
        PushPhase.APPROACH: (jnp.linalg.norm(error[:2]) < REACH_XY_TOLERANCE) & (jnp.abs(error[2]) < REACH_Z_TOLERANCE),
        PushPhase.DESCEND: (jnp.linalg.norm(error) < CONTACT_TOLERANCE) | (timer > DESCEND_TIMEOUT),
        PushPhase.PUSHING: done | (timer > PUSH_TIMEOUT),
        PushPhase.BACK_OFF: (jnp.linalg.norm(error) < BACK_OFF_TOLERANCE) | (timer > BACK_OFF_TIMEOUT),
    }
    return jnp.select([phase == p for p in arrived], list(arrived.values()), False)


def push_stroke(stroke: Stroke, carry: ExpertCarry, tcp: jax.Array) -> Command:
    """The command of one `PushPhase` step along ``stroke`` (shared by `push` and `actuate`): fingers closed, the
    palm's long side (the finger axis) across the push so its short side leads; slipping off the contact point
    while pushing (and not done) starts over."""
    phase = carry.phase
    targets = _stroke_targets(stroke, tcp)
    error = targets[phase] - tcp
    finger_angle = jnp.arctan2(stroke.direction[1], stroke.direction[0]) + np.pi / 2
    slipped = (phase == PushPhase.PUSHING) & (jnp.linalg.norm(tcp - stroke.contact) > PUSH_SLIP_DISTANCE)
    arrived = _stroke_arrived(carry, error, stroke.done)
    next_phase = jnp.where(slipped & ~stroke.done, PushPhase.APPROACH, jnp.where(arrived, phase + 1, phase))
    finished = (phase == PushPhase.RETREAT) & (jnp.abs(error[2]) < HEIGHT_TOLERANCE)
    speed_limit = jnp.select([phase == PushPhase.DESCEND, (phase == PushPhase.PUSHING) | (phase == PushPhase.BACK_OFF)],
                             [PUSH_DESCEND_SPEED, PUSH_SPEED], FULL_SPEED)
    return Command(targets[phase], finger_angle, phase <= PushPhase.PUSHING, jnp.ones((), bool), speed_limit,
                   next_phase, finished)


def push(tables: SuiteTables, carry: ExpertCarry, state: State) -> Command:
    """Push the goal's subject along the table to the centre of the goal's region (`PushPhase`).

    The stroke starts behind the object (its push half width + PUSH_CLEARANCE back from its origin, on the line
    from the region centre through it) at PUSH_HEIGHT; near the goal the lead shrinks to the remaining distance,
    so the object stops there. Done within PUSH_TOLERANCE of the centre.
    """
    goal = current_goal(tables, carry, state)
    data = state.data
    object_xy = data.xpos[tables.objects.at(goal.subject).body][:2]
    goal_xy = (data.xpos[goal.target_body] + data.xmat[goal.target_body] @ goal.region_centre)[:2]
    to_goal = goal_xy - object_xy
    distance = jnp.linalg.norm(to_goal)
    direction_xy = to_goal / jnp.maximum(distance, MIN_PUSH_DISTANCE)
    behind = object_xy - direction_xy * (tables.objects.at(goal.subject).push_half_width + PUSH_CLEARANCE)
    contact = jnp.concatenate([behind, jnp.full((1,), PUSH_HEIGHT)])
    direction = jnp.concatenate([direction_xy, jnp.zeros(1)])
    stroke = Stroke(contact, direction, jnp.minimum(PUSH_LEAD, distance), 0.0, distance < PUSH_TOLERANCE)
    return push_stroke(stroke, carry, hand_pose(tables, state).position)


def actuate(tables: SuiteTables, carry: ExpertCarry, state: State) -> Command:
    """Move the goal's articulation (a drawer, a knob, a door) to the goal's end of its range (`PushPhase`).

    ``Open``/``TurnOn`` push along the articulation's opening contact, ``Close``/``TurnOff`` along its closing
    one (both in the moving body's frame, so the stroke follows the part as it moves), PUSH_LEAD ahead, until the
    joint is past OPEN_TARGET (or below CLOSE_TARGET) of its range.
    """
    goal = current_goal(tables, carry, state)
    data = state.data
    joint = tables.joints.at(goal.subject)
    increase = (goal.kind == OPEN) | (goal.kind == TURN_ON)  # Close and TurnOff decrease the joint
    rotation = data.xmat[joint.body]

    def side(opening: jax.Array, closing: jax.Array) -> jax.Array:
        return jnp.where(increase, opening, closing)

    contact = data.xpos[joint.body] + rotation @ side(joint.opening.point, joint.closing.point)
    direction = rotation @ side(joint.opening.direction, joint.closing.direction)
    back_off = side(joint.opening.back_off, joint.closing.back_off)
    fraction = predicates.joint_fraction(data.qpos[joint.qpos_adr], joint.lower, joint.upper)
    done = jnp.where(increase, fraction >= OPEN_TARGET, fraction <= CLOSE_TARGET)
    return push_stroke(Stroke(contact, direction, PUSH_LEAD, back_off, done), carry,
                       hand_pose(tables, state).position)
