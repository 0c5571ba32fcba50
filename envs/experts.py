"""Scripted pick-and-place experts: one batched JAX state machine for every task of every suite.

Phases: approach above the grasp point (aligning the finger axis), descend, close, lift, carry above the place
point, lower, release, retreat. The expert reads privileged state (object and target poses from
``State.data``) and the task tables of the env; every target is recomputed from the current poses each step, so
it corrects for objects that slip or swing. If the object is lost while carrying, it starts over.

Diversity for demonstrations: ``noise_scale`` adds Gaussian noise to the motion dimensions of each action;
``timing_jitter`` adds 0..timing_jitter extra steps to each close and release.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import robot, rotations
from envs.core import Env, State
from envs.suites.base import GRASP_RIM

APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT = range(8)
HOVER_HEIGHT = 0.30  # TCP height for moving to the grasp point
APPROACH_CLEARANCE = 0.10  # at least this far above the grasp point while moving horizontally
CARRY_BOTTOM_HEIGHT = 0.29  # carried objects' lowest point, clear of every fixture
CLOSE_STEPS, RELEASE_STEPS = 5, 4
LOST_DISTANCE = 0.05  # grasp point this far from the TCP while carrying = dropped


class Policy(NamedTuple):
    """A batched policy: ``init(num_envs) -> carry``; ``step(carry, state, rng) -> (carry, actions (N, 7))``."""

    init: Callable
    step: Callable


def _wrap_half_turn(angle: jax.Array) -> jax.Array:
    """Angle modulo π into [-π/2, π/2): a parallel gripper is symmetric under half turns."""
    return (angle + np.pi / 2) % np.pi - np.pi / 2


def expert_policy(env: Env, noise_scale: float = 0.0, timing_jitter: int = 0) -> Policy:
    """The scripted expert for ``env``'s suite (all tasks)."""
    objects = env.suite.objects
    grasp_kind = jnp.asarray([o.grasp_kind for o in objects])
    grasp_height = jnp.asarray([o.grasp_height for o in objects], jnp.float32)
    grasp_axis = jnp.asarray([o.grasp_axis for o in objects])
    grasp_radius = jnp.asarray([o.grasp_radius for o in objects], jnp.float32)
    rim_segments = jnp.asarray([o.rim_segments for o in objects], jnp.float32)
    bottom = jnp.asarray([o.bottom for o in objects], jnp.float32)
    object_bodies = jnp.asarray(env.object_bodies)

    def init(num_envs: int) -> dict[str, jax.Array]:
        zeros = jnp.zeros((num_envs,), jnp.int32)
        return {"phase": zeros, "timer": zeros, "jitter": zeros}

    def single(carry, state: State, rng):
        data, task = state.data, state.info["task_id"]
        phase, timer = carry["phase"], carry["timer"]
        subject = jnp.asarray(env.goal_subject)[task]
        body = object_bodies[subject]
        object_position, object_rotation = data.xpos[body], data.xmat[body]
        tcp, tcp_quat = data.xpos[env.gripper_body], data.xquat[env.gripper_body]
        tcp_rotation = data.xmat[env.gripper_body]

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
        hover_z = jnp.maximum(HOVER_HEIGHT, grasp_z + APPROACH_CLEARANCE)

        # Place point: the target's region centre (In) or origin (On); heights via the object's lowest point.
        target = jnp.asarray(env.goal_target_body)[task]
        place = data.xpos[target] + data.xmat[target] @ jnp.asarray(env.goal_region_centre)[task]
        object_bottom = object_position[2] - bottom[subject]
        place_bottom = data.xpos[target][2] + jnp.asarray(env.goal_place_height)[task]
        carry_xy = tcp[:2] + place[:2] - object_position[:2]
        carry_z = tcp[2] + CARRY_BOTTOM_HEIGHT - object_bottom
        lower_z = tcp[2] + place_bottom - object_bottom

        targets = jnp.stack([
            jnp.concatenate([grasp_xy, hover_z[None]]),  # APPROACH
            jnp.concatenate([grasp_xy, grasp_z[None]]),  # DESCEND
            jnp.concatenate([grasp_xy, grasp_z[None]]),  # CLOSE
            jnp.concatenate([tcp[:2], carry_z[None]]),  # LIFT
            jnp.concatenate([carry_xy, carry_z[None]]),  # CARRY
            jnp.concatenate([carry_xy, lower_z[None]]),  # LOWER
            tcp,  # RELEASE
            jnp.concatenate([tcp[:2], hover_z[None]]),  # RETREAT
        ])
        error = targets[phase] - tcp
        finger_axis = tcp_rotation[:, 1]
        current_finger_angle = jnp.arctan2(finger_axis[1], finger_axis[0])
        yaw_error = _wrap_half_turn(finger_angle - current_finger_angle)

        jitter_key, noise_key = jax.random.split(rng)
        holding = (phase >= LIFT) & (phase <= LOWER)
        # Lost: the object is no longer where the grasp holds it (radially for rims, vertically for both).
        radial_offset = jnp.linalg.norm(tcp[:2] - object_position[:2]) - jnp.where(is_rim, grasp_radius[subject], 0.0)
        vertical_offset = tcp[2] - object_position[2] - grasp_height[subject]
        lost = holding & ((jnp.abs(radial_offset) > LOST_DISTANCE) | (jnp.abs(vertical_offset) > LOST_DISTANCE))
        advance = jnp.select(
            [phase == APPROACH, phase == DESCEND, phase == CLOSE, phase == LIFT, phase == CARRY, phase == LOWER,
             phase == RELEASE],
            [(jnp.linalg.norm(error[:2]) < 0.01) & (jnp.abs(error[2]) < 0.03) & (jnp.abs(yaw_error) < 0.05),
             (jnp.linalg.norm(error) < 0.006) | (timer > 25),
             timer >= CLOSE_STEPS + carry["jitter"],
             jnp.abs(error[2]) < 0.02,
             (jnp.linalg.norm(place[:2] - object_position[:2]) < 0.008) & (timer >= 2),
             (jnp.abs(place_bottom - object_bottom) < 0.005) | (timer > 20),
             timer >= RELEASE_STEPS + carry["jitter"]],
            False)
        next_phase = jnp.where(lost, APPROACH, jnp.where(advance, phase + 1, phase))
        next_timer = jnp.where(next_phase == phase, timer + 1, 0)
        next_jitter = jnp.where(next_phase == phase, carry["jitter"],
                                jax.random.randint(jitter_key, (), 0, timing_jitter + 1))

        # Motion: proportional in position; rotation keeps the hand pointing down with the finger axis aligned
        # (only before grasping: a held object is not turned).
        # Slower where precision matters and while carrying (a rim-held bowl swings).
        speed_limit = jnp.select([(phase == DESCEND) | (phase == LOWER), phase == CARRY], [0.5, 0.6], 1.0)
        move = jnp.clip(error / robot.POSITION_SCALE, -speed_limit, speed_limit)
        desired_yaw_error = jnp.where(phase <= DESCEND, yaw_error, 0.0)
        desired_finger_angle = current_finger_angle + desired_yaw_error
        # Pointing down with local y along angle φ is R_z(φ + π/2) R_x(π).
        desired_quat = rotations.quat_mul(rotations.yaw_quat(desired_finger_angle + np.pi / 2),
                                          jnp.asarray(robot.POINTING_DOWN))
        rotation_error = rotations.quat_to_axis_angle(rotations.quat_mul(desired_quat, rotations.quat_conj(tcp_quat)))
        turn = jnp.clip(rotation_error / robot.ROTATION_SCALE, -1.0, 1.0)
        close = (phase >= CLOSE) & (phase <= LOWER)
        motion = jnp.concatenate([move, turn])
        motion = motion + noise_scale * jax.random.normal(noise_key, motion.shape)
        action = jnp.concatenate([jnp.clip(motion, -1.0, 1.0), jnp.where(close, 1.0, -1.0)[None]])
        return {"phase": next_phase, "timer": next_timer, "jitter": next_jitter}, action

    def step(carry, state: State, rng):
        rngs = jax.random.split(rng, state.done.shape[0])
        return jax.vmap(single)(carry, state, rngs)

    return Policy(init, step)
