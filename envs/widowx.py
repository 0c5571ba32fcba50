"""A WidowX-250-like 6-DoF arm built from primitives, its forward kinematics in JAX, and Bridge's action.

The kinematic chain follows the public ``wx250s`` description (Interbotix): waist (z) 0.072 m above the base,
shoulder (y) 0.03865 m above the waist, elbow (y) at (0.04975, 0, 0.25) from the shoulder, forearm roll (x)
0.175 m along the forearm, wrist angle (y) 0.075 m further, wrist rotate (x) 0.065 m further, and the tool centre
point (TCP, between the finger pads) 0.093575 m past the wrist rotate joint (0.043 + 0.023 + 0.027575). The joint
ranges are that description's. Links are cylinders that never collide (MJX speed); only the palm and the two
finger pads (parallel, on slide joints) touch things, as the floating gripper's do (`envs.robot`).

Frames: the TCP body is named ``gripper`` and uses `envs.robot`'s convention (local z from the palm to the
fingertips, fingers closing along local y), so the scripted expert and the proprioception serve both robots.

Control (Bridge's 7-D action): Δxyz of the TCP in the world frame, Δ roll-pitch-yaw as a world-frame rotation
vector, and an absolute gripper command, each in [-1, 1] with `envs.robot`'s scaling (0.05 m and 0.5 rad per
unit; gripper -1 open, +1 closed). Each control step (5 Hz) the target pose is the *current* TCP pose plus the
delta; a damped-least-squares inverse kinematics on the chain's geometric Jacobian (`solve_ik`, pure JAX, batched
by vmap) turns it into joint targets for stiff joint position servos, which reach them within the step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs import robot

JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
# Each joint's origin in its parent link's frame, and its axis (wx250s).
JOINT_OFFSETS = np.array([[0, 0, 0.072], [0, 0, 0.03865], [0.04975, 0, 0.25], [0.175, 0, 0], [0.075, 0, 0],
                          [0.065, 0, 0]], np.float64)
JOINT_AXES = np.array([[0, 0, 1], [0, 1, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]], np.float64)
JOINT_LOWER = np.array([-3.14158, -1.88496, -2.14675, -3.14158, -1.74533, -3.14158])
JOINT_UPPER = np.array([3.14158, 1.98968, 1.60570, 3.14158, 2.14675, 3.14158])
TCP_OFFSET = 0.043 + 0.023 + 0.027575  # wrist rotate joint -> TCP along the tool axis (link x)
# The TCP frame in the last link's frame: R_y(π/2), so the TCP's z is the tool axis (link x) and its y the link's y.
TOOL_QUAT = (np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0)
TOOL_ROTATION = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], np.float64)

# The arm stands on an 8 cm mount at the back of the table, facing +x (so that the expert's 0.3 m hover height
# stays within reach over the whole workspace).
BASE_POSITION = (-0.42, 0.0, 0.08)
# A TCP pose the arm starts from: above the workspace, pointing down, fingers along world y.
HOME_TCP = (-0.12, 0.0, 0.22)

FINGER_OPEN = 0.037  # each pad's inner face from the centre line when open (wx250s finger range 0.015-0.037 m)
FINGER_CLOSED_TARGET = -0.012  # aimed past the centre line so a held object is squeezed at the force limit
# Finger joint damping (N·s/m): the 15 N servo force then closes the fingers at ~0.1 m/s (0.5 mm per 5 ms physics
# step, ~0.25 s from open to a 2 cm object, well within the expert's 1 s close). With light damping they would
# reach ~3 m/s, 1.5 cm per physics step, and tunnel into a thin object's side (the spoon is 1.4 cm tall) until the
# contact resolves through its top face: the pads ride up onto the object instead of squeezing it.
FINGER_DAMPING = 150.0

# Servo gains (N·m/rad) and joint damping (N·m·s/rad): stiff enough that a 5 cm / 0.5 rad step settles within
# the 0.2 s control step; armature (kg·m²) keeps the light distal links stable at the 5 ms physics step.
SERVO_KP = (400.0, 400.0, 300.0, 60.0, 60.0, 30.0)
JOINT_DAMPING = (25.0, 25.0, 18.0, 3.5, 3.5, 1.8)
ARMATURE = (0.08, 0.08, 0.06, 0.01, 0.01, 0.005)
# (mass kg, centre of mass along the link) of each moving link (wx250s inertial masses); gravity-compensated.
LINK_MASS = (0.48, 0.43, 0.23, 0.22, 0.085, 0.11)

IK_ITERATIONS = 6
IK_DAMPING = 0.02  # λ of damped least squares: bounds the joint step near singularities (m, rad scale)

# The finger pads (boxes in the TCP frame) reach this far past the TCP toward the fingertips: grasps of flat
# objects put the TCP at least this high above the table.
PAD_HALF = (0.009, 0.006, 0.022)
PAD_CENTRE_Z = -0.005
PAD_REACH = PAD_HALF[2] + PAD_CENTRE_Z

_ARM_RGBA = "0.12 0.12 0.13 1"
_PAD_RGBA = "0.25 0.25 0.27 1"


def _vec(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def arm_xml() -> tuple[str, str]:
    """(arm body, actuators) MJCF fragments; the arm's links use class ``visual`` (no contacts) except the palm
    and the finger pads (class ``gripper``)."""
    link_end = list(JOINT_OFFSETS[1:]) + [np.array([TCP_OFFSET - 0.03, 0, 0])]
    bodies = []
    for name, offset, axis, lower, upper, damping, armature, mass, end in zip(
            JOINTS, JOINT_OFFSETS, JOINT_AXES, JOINT_LOWER, JOINT_UPPER, JOINT_DAMPING, ARMATURE, LINK_MASS,
            link_end):
        bodies.append(
            f'<body name="wx_{name}_link" pos="{_vec(offset)}" gravcomp="1">'
            f'<joint name="{name}" type="hinge" axis="{_vec(axis)}" range="{lower:.6g} {upper:.6g}" '
            f'damping="{damping}" armature="{armature}"/>'
            f'<inertial pos="{_vec(np.asarray(end) / 2)}" mass="{mass}" diaginertia="5e-4 5e-4 5e-4"/>'
            f'<geom class="visual" type="cylinder" fromto="0 0 0 {_vec(end)}" size="0.02" rgba="{_ARM_RGBA}"/>')
    fingers = "".join(
        f'<body name="finger_{side}" gravcomp="1">'
        f'<joint name="finger_{side}" type="slide" axis="0 {sign} 0" range="0 {FINGER_OPEN}" damping="{FINGER_DAMPING}" '
        f'armature="0.01"/>'
        f'<geom name="finger_{side}" class="gripper" type="box" pos="0 {sign * PAD_HALF[1]} {PAD_CENTRE_Z}" '
        f'size="{_vec(PAD_HALF)}" mass="0.016" rgba="{_PAD_RGBA}"/>'
        '</body>'
        for side, sign in (("left", 1), ("right", -1)))
    tcp = (f'<body name="gripper" pos="{TCP_OFFSET} 0 0" quat="{_vec(TOOL_QUAT)}" gravcomp="1">'
           '<inertial pos="0 0 -0.03" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>'
           f'<geom name="palm" class="gripper" type="box" pos="0 0 -0.04" size="0.02 0.05 0.012" '
           f'rgba="{_ARM_RGBA}"/>'
           + fingers + '</body>')
    base = (f'<body name="wx_base" pos="{_vec(BASE_POSITION)}">'
            f'<geom class="visual" type="box" pos="0 0 {0.02 - BASE_POSITION[2] / 2}" '
            f'size="0.06 0.06 {BASE_POSITION[2] / 2 + 0.02}" rgba="{_ARM_RGBA}"/>'
            + "".join(bodies) + tcp + "</body>" * len(JOINTS) + "</body>")
    actuators = "".join(
        f'<position name="{name}" joint="{name}" kp="{kp}" ctrlrange="{lower:.6g} {upper:.6g}"/>'
        for name, kp, lower, upper in zip(JOINTS, SERVO_KP, JOINT_LOWER, JOINT_UPPER))
    actuators += "".join(
        f'<position name="finger_{side}" joint="finger_{side}" kp="1000" '
        f'ctrlrange="{FINGER_CLOSED_TARGET} {FINGER_OPEN}" forcerange="-15 15"/>'
        for side in ("left", "right"))
    return base, actuators


# ------------------------------------------------------------------------------------------- kinematics
class Kinematics(NamedTuple):
    """The chain's pose for one joint configuration (world frame)."""

    joint_origins: jax.Array  # (6, 3)
    joint_axes: jax.Array  # (6, 3) unit
    tcp_position: jax.Array  # (3,)
    tcp_rotation: jax.Array  # (3, 3) columns = the TCP frame's axes


def _axis_rotation(axis: np.ndarray, angle: jax.Array) -> jax.Array:
    """(3, 3) rotation by ``angle`` about a coordinate axis (a unit vector of the standard basis)."""
    cos, sin = jnp.cos(angle), jnp.sin(angle)
    skew = jnp.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], cos.dtype)
    outer = jnp.asarray(np.outer(axis, axis), cos.dtype)
    return cos * jnp.eye(3, dtype=cos.dtype) + sin * skew + (1 - cos) * outer


def forward_kinematics(q: jax.Array, base_position=BASE_POSITION) -> Kinematics:
    """Forward kinematics of joint angles ``q`` (6,) for an arm whose base is at ``base_position``, unrotated."""
    position = jnp.asarray(base_position, q.dtype)
    rotation = jnp.eye(3, dtype=q.dtype)
    origins, axes = [], []
    for i in range(len(JOINTS)):
        position = position + rotation @ jnp.asarray(JOINT_OFFSETS[i], q.dtype)
        origins.append(position)
        axes.append(rotation @ jnp.asarray(JOINT_AXES[i], q.dtype))
        rotation = rotation @ _axis_rotation(JOINT_AXES[i], q[i])
    tcp_position = position + rotation @ jnp.asarray([TCP_OFFSET, 0.0, 0.0], q.dtype)
    return Kinematics(jnp.stack(origins), jnp.stack(axes), tcp_position,
                      rotation @ jnp.asarray(TOOL_ROTATION, q.dtype))


def jacobian(kinematics: Kinematics) -> jax.Array:
    """(6, 6) geometric Jacobian of the TCP: rows (linear velocity, angular velocity), one column per joint."""
    linear = jnp.cross(kinematics.joint_axes, kinematics.tcp_position - kinematics.joint_origins)
    return jnp.concatenate([linear.T, kinematics.joint_axes.T], axis=0)


def orientation_error(rotation: jax.Array, target_rotation: jax.Array) -> jax.Array:
    """(3,) world-frame rotation error ½ Σ_k r_k × r*_k of two (3, 3) rotations: the rotation vector taking
    ``rotation`` to ``target_rotation`` to first order (exact direction, magnitude sin θ for one axis)."""
    return 0.5 * jnp.sum(jnp.cross(rotation.T, target_rotation.T), axis=0)


def solve_ik(q: jax.Array, target_position: jax.Array, target_rotation: jax.Array,
             iterations: int = IK_ITERATIONS, damping: float = IK_DAMPING,
             base_position=BASE_POSITION) -> jax.Array:
    """Joint angles (6,) near ``q`` (6,) that bring the TCP to ``target_position`` (3,) and ``target_rotation``
    (3, 3): ``iterations`` damped-least-squares steps Δq = Jᵀ(JJᵀ + λ²I)⁻¹e, each clipped to the joint ranges."""
    lower, upper = jnp.asarray(JOINT_LOWER, q.dtype), jnp.asarray(JOINT_UPPER, q.dtype)

    def iterate(_, q):
        kinematics = forward_kinematics(q, base_position)
        error = jnp.concatenate([target_position - kinematics.tcp_position,
                                 orientation_error(kinematics.tcp_rotation, target_rotation)])
        j = jacobian(kinematics)
        step = j.T @ jnp.linalg.solve(j @ j.T + damping ** 2 * jnp.eye(6, dtype=q.dtype), error)
        return jnp.clip(q + step, lower, upper)

    return jax.lax.fori_loop(0, iterations, iterate, q)


def home_joints() -> np.ndarray:
    """(6,) joint angles with the TCP at `HOME_TCP`, pointing down with the fingers along world y."""
    start = jnp.asarray([0.0, -0.3, 0.6, 0.0, 1.2, 0.0], jnp.float64 if jax.config.x64_enabled else jnp.float32)
    down = jnp.asarray(robot_pointing_down(np.pi / 2), start.dtype)
    return np.asarray(solve_ik(start, jnp.asarray(HOME_TCP, start.dtype), down, iterations=200))


def robot_pointing_down(finger_angle: float) -> np.ndarray:
    """(3, 3) rotation of a TCP pointing down with its finger axis (local y) at world angle ``finger_angle``:
    R_z(finger_angle + π/2) R_x(π), `envs.robot`'s convention."""
    yaw = finger_angle + np.pi / 2
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    return rz @ np.diag([1.0, -1.0, -1.0])


# ------------------------------------------------------------------------------------------- action
class ArmIndices(NamedTuple):
    """Where the arm lives in the model (Python ints)."""

    joint_qpos_adr: tuple[int, ...]  # the 6 arm joints' qpos addresses, in `JOINTS` order
    tcp_body: int


def target_pose(data: mjx.Data, action: jax.Array, tcp_body: int) -> tuple[jax.Array, jax.Array]:
    """The commanded TCP pose: the current pose plus the action's (clipped, finite) delta (`robot`'s scaling)."""
    position = data.xpos[tcp_body] + robot.POSITION_SCALE * action[:3]
    delta = _rotation_from_vector(robot.ROTATION_SCALE * action[3:6])
    return position, delta @ data.xmat[tcp_body]


def _rotation_from_vector(rotvec: jax.Array) -> jax.Array:
    """(3, 3) rotation of a rotation vector (Rodrigues); exact at zero."""
    angle = jnp.linalg.norm(rotvec)
    safe = jnp.where(angle > 1e-9, angle, 1.0)
    axis = jnp.where(angle > 1e-9, rotvec / safe, jnp.zeros_like(rotvec))
    skew = jnp.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return jnp.eye(3) + jnp.sin(angle) * skew + (1 - jnp.cos(angle)) * skew @ skew


def apply_action(data: mjx.Data, action: jax.Array, arm: ArmIndices) -> mjx.Data:
    """Joint targets from the IK of the commanded pose (6 servos), and the finger targets (2), as ``ctrl``."""
    q = data.qpos[jnp.asarray(arm.joint_qpos_adr)]
    position, rotation = target_pose(data, action, arm.tcp_body)
    joint_targets = solve_ik(q, position, rotation)
    finger_target = FINGER_OPEN * (1.0 - action[6]) / 2.0 + FINGER_CLOSED_TARGET * (1.0 + action[6]) / 2.0
    return data.replace(ctrl=jnp.concatenate([joint_targets, jnp.full((2,), finger_target)]).astype(data.ctrl.dtype))


__all__ = ["JOINTS", "ArmIndices", "Kinematics", "apply_action", "arm_xml", "forward_kinematics", "home_joints",
           "jacobian", "robot_pointing_down", "solve_ik", "target_pose"]
