"""Scripted experts: one batched JAX state machine for every task of every suite.

A task's goals are achieved in order, each by one *primitive* (the goal's ``primitive``):

* pick-and-place (``On``/``In``/``At``): approach above the grasp point (aligning the finger axis), descend,
  close, lift, carry above the place point, lower, release, retreat. Containers with a roof (a microwave) are
  entered horizontally: carry to an entry point in front, go down to release height, move in, lower, release,
  withdraw the same way.
* push (an object along the table into an ``At`` region): the closed fingers go down behind the object and push
  it toward the region centre.
* actuate (``Open``/``Close``/``TurnOn``/``TurnOff``): the closed fingers go down at the articulation's contact
  point (a drawer handle, a door face, a knob's lever) and push along its direction until the joint is there.

The stage (which goal), the phase within the primitive and a timer are the carry; the expert reads privileged
state (object, fixture and joint poses from ``State.data``) and the task tables of the env; every target is
recomputed from the current poses each step, so it corrects for objects that slip or swing and follows drawers
and doors as they move. If the object is lost while carrying (or the fingers slip off a handle), the primitive
starts over.

Diversity for demonstrations: ``noise_scale`` adds Gaussian noise to the motion dimensions of each action;
``timing_jitter`` adds 0..timing_jitter extra steps to each close and release.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import predicates, robot, rotations
from envs.core import Env, State
from envs.suites.base import ACTUATE, GRASP_RIM, NO_GOAL, OPEN, PICK_PLACE, PUSH, TURN_ON

# Pick-and-place phases. ENTER, INSERT and WITHDRAW are skipped unless the goal has an entry point.
(APPROACH, DESCEND, CLOSE_FINGERS, LIFT, CARRY, ENTER, INSERT, LOWER, RELEASE, WITHDRAW, RETREAT) = range(11)
# Push / actuate phases.
PUSH_APPROACH, PUSH_DESCEND, PUSHING, PUSH_BACK_OFF, PUSH_RETREAT = range(5)

HOVER_HEIGHT = 0.30  # TCP height for moving to the grasp point
MAX_HOVER_HEIGHT = 0.6  # (an object stuck to the open fingers must not lift the hover point forever)
APPROACH_CLEARANCE = 0.10  # at least this far above the grasp point while moving horizontally
CARRY_BOTTOM_HEIGHT = 0.29  # carried objects' lowest point, clear of every fixture
ENTRY_CLEARANCE = 0.02  # carried object's bottom above its release height while moving into a container
CLOSE_STEPS, RELEASE_STEPS = 5, 4
LOST_DISTANCE = 0.05  # grasp point this far from the TCP while carrying = dropped
PUSH_LEAD = 0.04  # the push target runs this far ahead of the contact point
PUSH_SLIP_DISTANCE = 0.07  # TCP this far from the (moving) contact point while pushing = slipped off
PUSH_CLEARANCE = 0.026  # TCP behind a pushed object's face: the palm's half width + a margin
PUSH_HEIGHT = 0.03  # TCP height when pushing objects along the table
PUSH_TOLERANCE = 0.01  # a pushed object this close to the region centre is there
PUSH_TIMEOUT = 80
# Where the expert drives a joint before letting go: well past the predicates' thresholds.
OPEN_TARGET, CLOSE_TARGET = 0.92, 0.01


class ExpertPolicy(NamedTuple):
    """A scripted expert as a batched ``envs.rollout`` policy: ``init(num_envs) -> carry``; ``step(carry, state,
    rng) -> (carry, actions (N, 7))``."""

    init: Callable
    step: Callable


class _Command(NamedTuple):
    """One primitive's output for this step."""

    target: jax.Array  # (3,) TCP position to move toward
    finger_angle: jax.Array  # desired world angle of the finger axis
    align: jax.Array  # bool: turn the hand toward finger_angle
    grip: jax.Array  # bool: fingers closed
    speed_limit: jax.Array
    next_phase: jax.Array
    finished: jax.Array  # bool: the primitive is complete (its last phase is done)


def _wrap_half_turn(angle: jax.Array) -> jax.Array:
    """Angle modulo π into [-π/2, π/2): a parallel gripper is symmetric under half turns."""
    return (angle + np.pi / 2) % np.pi - np.pi / 2


def expert_policy(env: Env, noise_scale: float = 0.0, timing_jitter: int = 0) -> ExpertPolicy:
    """The scripted expert for ``env``'s suite (all tasks)."""
    objects = env.suite.objects
    grasp_kind = jnp.asarray([o.grasp_kind for o in objects])
    grasp_height = jnp.asarray([o.grasp_height for o in objects], jnp.float32)
    grasp_axis = jnp.asarray([o.grasp_axis for o in objects])
    grasp_radius = jnp.asarray([o.grasp_radius for o in objects], jnp.float32)
    rim_segments = jnp.asarray([o.rim_segments for o in objects], jnp.float32)
    bottom = jnp.asarray([o.bottom for o in objects], jnp.float32)
    push_half_width = jnp.asarray([o.push_half_width for o in objects], jnp.float32)
    object_bodies = jnp.asarray(env.object_bodies)
    num_stages = jnp.asarray((env.goal_kind != NO_GOAL).sum(axis=1), jnp.int32)

    def init(num_envs: int) -> dict[str, jax.Array]:
        zeros = jnp.zeros((num_envs,), jnp.int32)
        return {"stage": zeros, "phase": zeros, "timer": zeros, "jitter": zeros}

    def single(carry, state: State, rng):
        data, task = state.data, state.info["task_id"]
        stage, phase, timer = carry["stage"], carry["phase"], carry["timer"]
        goal = lambda table: jnp.asarray(table)[task, stage]
        tcp, tcp_quat = data.xpos[env.gripper_body], data.xquat[env.gripper_body]
        finger_axis = data.xmat[env.gripper_body][:, 1]
        current_finger_angle = jnp.arctan2(finger_axis[1], finger_axis[0])
        jitter_key, noise_key = jax.random.split(rng)
        common = {"goal": goal, "data": data, "tcp": tcp, "phase": phase, "timer": timer,
                  "jitter": carry["jitter"], "current_finger_angle": current_finger_angle}

        # Only the primitives the suite's tasks use are traced (a suite without articulations has no joints).
        primitive = goal(env.goal_primitive)
        command = None
        for kind in used_primitives:
            candidate = primitives[kind](**common)
            command = candidate if command is None else jax.tree.map(
                lambda new, old, kind=kind: jnp.where(primitive == kind, new, old), candidate, command)

        # The last stage's final phase holds (as a single-goal expert always did).
        next_stage_exists = stage + 1 < num_stages[task]
        move_on = command.finished & next_stage_exists
        next_stage = jnp.where(move_on, stage + 1, stage)
        next_phase = jnp.where(move_on, 0, command.next_phase)
        changed = (next_phase != phase) | (next_stage != stage)
        next_timer = jnp.where(changed, 0, timer + 1)
        next_jitter = jnp.where(changed, jax.random.randint(jitter_key, (), 0, timing_jitter + 1), carry["jitter"])

        # Motion: proportional in position; rotation keeps the hand pointing down with the finger axis at the
        # commanded angle while ``align`` (a held object is not turned).
        error = command.target - tcp
        move = jnp.clip(error / robot.POSITION_SCALE, -command.speed_limit, command.speed_limit)
        yaw_error = _wrap_half_turn(command.finger_angle - current_finger_angle)
        desired_finger_angle = current_finger_angle + jnp.where(command.align, yaw_error, 0.0)
        # Pointing down with local y along angle φ is R_z(φ + π/2) R_x(π).
        desired_quat = rotations.quat_mul(rotations.yaw_quat(desired_finger_angle + np.pi / 2),
                                          jnp.asarray(robot.POINTING_DOWN))
        rotation_error = rotations.quat_to_axis_angle(rotations.quat_mul(desired_quat, rotations.quat_conj(tcp_quat)))
        turn = jnp.clip(rotation_error / robot.ROTATION_SCALE, -1.0, 1.0)
        motion = jnp.concatenate([move, turn])
        motion = motion + noise_scale * jax.random.normal(noise_key, motion.shape)
        action = jnp.concatenate([jnp.clip(motion, -1.0, 1.0), jnp.where(command.grip, 1.0, -1.0)[None]])
        return {"stage": next_stage, "phase": next_phase, "timer": next_timer, "jitter": next_jitter}, action

    def _pick_place(goal, data, tcp, phase, timer, jitter, current_finger_angle) -> _Command:
        subject = goal(env.goal_subject)
        body = object_bodies[subject]
        object_position, object_rotation = data.xpos[body], data.xmat[body]

        # Grasp point and finger-axis direction from the object's current pose.
        object_yaw = jnp.arctan2(object_rotation[1, 0], object_rotation[0, 0])
        segment = 2 * np.pi / rim_segments[subject]
        rim_angle = object_yaw + segment * jnp.round((np.pi / 2 - object_yaw) / segment)
        axis = object_rotation[:, grasp_axis[subject]]
        is_rim = grasp_kind[subject] == GRASP_RIM
        finger_angle = jnp.where(is_rim, rim_angle, jnp.arctan2(axis[1], axis[0]))
        grasp_xy = object_position[:2] + jnp.where(
            is_rim, grasp_radius[subject] * jnp.stack([jnp.cos(rim_angle), jnp.sin(rim_angle)]), 0.0)
        grasp_z = object_position[2] + grasp_height[subject]
        hover_z = jnp.clip(grasp_z + APPROACH_CLEARANCE, HOVER_HEIGHT, MAX_HOVER_HEIGHT)

        # Place point: the target's region centre (In/At) or origin (On) plus the goal's offset; heights via the
        # object's lowest point. With an entry point, the object is carried in front of the place point first.
        target = goal(env.goal_target_body)
        target_rotation = data.xmat[target]
        place = data.xpos[target] + target_rotation @ (goal(env.goal_region_centre) + goal(env.goal_place_offset))
        has_entry = goal(env.goal_has_entry)
        entry = place + target_rotation @ goal(env.goal_entry)
        object_bottom = object_position[2] - bottom[subject]
        place_bottom = data.xpos[target][2] + goal(env.goal_place_height)
        carry_xy = tcp[:2] + place[:2] - object_position[:2]
        entry_xy = tcp[:2] + entry[:2] - object_position[:2]
        carry_z = tcp[2] + CARRY_BOTTOM_HEIGHT - object_bottom
        entry_z = tcp[2] + place_bottom + ENTRY_CLEARANCE - object_bottom
        lower_z = tcp[2] + place_bottom - object_bottom
        withdraw_xy = grasp_xy + entry[:2] - place[:2]

        position = lambda xy, z: jnp.concatenate([xy, jnp.reshape(z, (1,))])
        targets = jnp.stack([
            position(grasp_xy, hover_z),  # APPROACH
            position(grasp_xy, grasp_z),  # DESCEND
            position(grasp_xy, grasp_z),  # CLOSE_FINGERS
            position(tcp[:2], carry_z),  # LIFT
            position(jnp.where(has_entry, entry_xy, carry_xy), carry_z),  # CARRY
            position(entry_xy, entry_z),  # ENTER
            position(carry_xy, entry_z),  # INSERT
            position(carry_xy, lower_z),  # LOWER
            tcp,  # RELEASE
            position(withdraw_xy, tcp[2]),  # WITHDRAW
            position(tcp[:2], hover_z),  # RETREAT
        ])
        error = targets[phase] - tcp
        yaw_error = _wrap_half_turn(finger_angle - current_finger_angle)

        holding = (phase >= LIFT) & (phase <= LOWER)
        # Lost: the object is no longer where the grasp holds it (radially for rims, vertically for both).
        radial_offset = jnp.linalg.norm(tcp[:2] - object_position[:2]) - jnp.where(is_rim, grasp_radius[subject], 0.0)
        vertical_offset = tcp[2] - object_position[2] - grasp_height[subject]
        lost = holding & ((jnp.abs(radial_offset) > LOST_DISTANCE) | (jnp.abs(vertical_offset) > LOST_DISTANCE))
        carry_goal = jnp.where(has_entry, entry[:2], place[:2])
        advance = jnp.select(
            [phase == APPROACH, phase == DESCEND, phase == CLOSE_FINGERS, phase == LIFT, phase == CARRY,
             phase == ENTER, phase == INSERT, phase == LOWER, phase == RELEASE, phase == WITHDRAW],
            [(jnp.linalg.norm(error[:2]) < 0.01) & (jnp.abs(error[2]) < 0.03) & (jnp.abs(yaw_error) < 0.05),
             (jnp.linalg.norm(error) < 0.006) | (timer > 25),
             timer >= CLOSE_STEPS + jitter,
             jnp.abs(error[2]) < 0.02,
             (jnp.linalg.norm(carry_goal - object_position[:2]) < 0.008) & (timer >= 2),
             jnp.linalg.norm(error) < 0.01,
             (jnp.linalg.norm(place[:2] - object_position[:2]) < 0.008) & (timer >= 2),
             (jnp.abs(place_bottom - object_bottom) < 0.005) | (timer > 20),
             timer >= RELEASE_STEPS + jitter,
             jnp.linalg.norm(error[:2]) < 0.015],
            False)
        following = phase + 1
        following = jnp.where(~has_entry & ((following == ENTER) | (following == INSERT)), LOWER, following)
        following = jnp.where(~has_entry & (following == WITHDRAW), RETREAT, following)
        next_phase = jnp.where(lost, APPROACH, jnp.where(advance, following, phase))
        finished = (phase == RETREAT) & (jnp.abs(error[2]) < 0.02)
        # Slower where precision matters and while carrying (a rim-held bowl swings).
        speed_limit = jnp.select([(phase == DESCEND) | (phase == LOWER) | (phase >= ENTER) & (phase <= INSERT)
                                  | (phase == WITHDRAW), phase == CARRY], [0.5, 0.6], 1.0)
        return _Command(targets[phase], finger_angle, phase <= DESCEND, (phase >= CLOSE_FINGERS) & (phase <= LOWER),
                        speed_limit, next_phase, finished)

    def _push_command(contact, direction, lead, back_off, done, tcp, phase, timer) -> _Command:
        """Shared by push and actuate: ``contact`` (3,) TCP start point, ``direction`` (3,) unit push direction
        (both world frame, from the current poses), ``lead`` how far ahead of the contact point the TCP is driven,
        ``back_off`` how far it backs off afterwards, ``done`` whether the pushed thing is where it should be."""
        targets = jnp.stack([
            contact.at[2].set(HOVER_HEIGHT),  # PUSH_APPROACH
            contact,  # PUSH_DESCEND
            contact + lead * direction,  # PUSHING
            contact - back_off * direction,  # PUSH_BACK_OFF
            tcp.at[2].set(HOVER_HEIGHT),  # PUSH_RETREAT
        ])
        error = targets[phase] - tcp
        # The palm's long side (the finger axis) across the push, so its short side leads.
        finger_angle = jnp.arctan2(direction[1], direction[0]) + np.pi / 2
        slipped = (phase == PUSHING) & (jnp.linalg.norm(tcp - contact) > PUSH_SLIP_DISTANCE)
        advance = jnp.select(
            [phase == PUSH_APPROACH, phase == PUSH_DESCEND, phase == PUSHING, phase == PUSH_BACK_OFF],
            [(jnp.linalg.norm(error[:2]) < 0.01) & (jnp.abs(error[2]) < 0.03),
             (jnp.linalg.norm(error) < 0.008) | (timer > 25),
             done | (timer > PUSH_TIMEOUT),
             (jnp.linalg.norm(error) < 0.01) | (timer > 15)],
            False)
        next_phase = jnp.where(slipped & ~done, PUSH_APPROACH, jnp.where(advance, phase + 1, phase))
        finished = (phase == PUSH_RETREAT) & (jnp.abs(error[2]) < 0.02)
        speed_limit = jnp.select([phase == PUSH_DESCEND, (phase == PUSHING) | (phase == PUSH_BACK_OFF)],
                                 [0.6, 0.4], 1.0)
        return _Command(targets[phase], finger_angle, phase <= PUSHING, jnp.ones((), bool), speed_limit,
                        next_phase, finished)

    def _push(goal, data, tcp, phase, timer, jitter, current_finger_angle) -> _Command:
        del jitter, current_finger_angle
        subject = goal(env.goal_subject)
        object_xy = data.xpos[object_bodies[subject]][:2]
        target = goal(env.goal_target_body)
        goal_xy = (data.xpos[target] + data.xmat[target] @ goal(env.goal_region_centre))[:2]
        to_goal = goal_xy - object_xy
        distance = jnp.linalg.norm(to_goal)
        direction_xy = to_goal / jnp.maximum(distance, 1e-6)
        behind = object_xy - direction_xy * (push_half_width[subject] + PUSH_CLEARANCE)
        contact = jnp.concatenate([behind, jnp.full((1,), PUSH_HEIGHT)])
        direction = jnp.concatenate([direction_xy, jnp.zeros(1)])
        # Near the goal the lead shrinks to the remaining distance, so the object stops there.
        return _push_command(contact, direction, jnp.minimum(PUSH_LEAD, distance), 0.0, distance < PUSH_TOLERANCE,
                             tcp, phase, timer)

    def _actuate(goal, data, tcp, phase, timer, jitter, current_finger_angle) -> _Command:
        del jitter, current_finger_angle
        joint = goal(env.goal_subject)
        kind = goal(env.goal_kind)
        increase = (kind == OPEN) | (kind == TURN_ON)  # Close and TurnOff decrease the joint
        body = jnp.asarray(env.joint_body)[joint]
        rotation = data.xmat[body]
        pick = lambda opening, closing: jnp.where(increase, jnp.asarray(opening)[joint], jnp.asarray(closing)[joint])
        contact = data.xpos[body] + rotation @ pick(env.joint_open_point, env.joint_close_point)
        direction = rotation @ pick(env.joint_open_direction, env.joint_close_direction)
        back_off = pick(env.joint_open_back_off, env.joint_close_back_off)
        lower, upper = jnp.asarray(env.joint_lower)[joint], jnp.asarray(env.joint_upper)[joint]
        fraction = predicates.joint_fraction(data.qpos[jnp.asarray(env.joint_qpos_adr)[joint]], lower, upper)
        done = jnp.where(increase, fraction >= OPEN_TARGET, fraction <= CLOSE_TARGET)
        return _push_command(contact, direction, PUSH_LEAD, back_off, done, tcp, phase, timer)

    primitives = {PICK_PLACE: _pick_place, PUSH: _push, ACTUATE: _actuate}
    used_primitives = sorted(set(env.goal_primitive[env.goal_kind != NO_GOAL].tolist()))

    def step(carry, state: State, rng):
        rngs = jax.random.split(rng, state.done.shape[0])
        return jax.vmap(single)(carry, state, rngs)

    return ExpertPolicy(init, step)
