"""The floating parallel-jaw gripper and LIBERO's 7-D delta end-effector action.

The gripper is a free body (palm + two sliding finger pads, shaped like a Panda hand) tied to a mocap target by a
soft weld constraint: each control step moves the target to the *current* pose plus the commanded delta (as
robosuite's OSC controller does), and the constraint solver pulls the hand there while contacts push back.
The gripper's weight is compensated (``gravcomp``), so a zero action holds the pose. Fingers are position
actuators with a bounded force, so grasps are held by contact friction alone (no attachment).

Frames: the gripper's origin is the tool centre point (TCP, between the finger pads); its local z axis points
from the palm to the fingertips and the fingers close along local y. "Pointing down" is ``R_z(yaw) R_x(π)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from envs import rotations

POSITION_SCALE = 0.05  # metres per unit action (LIBERO / robosuite OSC default)
ROTATION_SCALE = 0.5  # radians per unit action
FINGER_OPEN = 0.04  # metres from the centre line to each pad when fully open
# The closed command aims past the centre line so a held object is squeezed with the actuator's force limit
# (a position servo aimed at 0 would only push kp × thickness/2).
FINGER_CLOSED_TARGET = -0.015
HOME_POSITION = (0.05, 0.0, 0.32)
POINTING_DOWN = (0.0, 1.0, 0.0, 0.0)

_GRIPPER_RGBA = "0.85 0.85 0.88 1"
_PAD_RGBA = "0.2 0.2 0.22 1"


def gripper_xml() -> tuple[str, str, str, str]:
    """(mocap body, gripper body, equality, actuators) MJCF fragments."""
    home = " ".join(map(str, HOME_POSITION))
    down = " ".join(map(str, POINTING_DOWN))
    mocap = f'<body name="gripper_target" mocap="true" pos="{home}" quat="{down}"/>'
    fingers = "".join(
        f'<body name="finger_{side}" gravcomp="1">'
        f'<joint name="finger_{side}" type="slide" axis="0 {sign} 0" range="0 {FINGER_OPEN}" damping="4" '
        f'armature="0.01"/>'
        f'<geom name="finger_{side}" class="gripper" type="box" pos="0 {sign * 0.007} 0" size="0.01 0.007 0.025" '
        f'mass="0.05" rgba="{_PAD_RGBA}"/>'
        '</body>'
        for side, sign in (("left", 1), ("right", -1)))
    gripper = (
        f'<body name="gripper" pos="{home}" quat="{down}" gravcomp="1">'
        '<freejoint name="gripper_joint"/>'
        '<inertial pos="0 0 -0.04" mass="0.6" diaginertia="0.002 0.002 0.002"/>'
        f'<geom name="palm" class="gripper" type="box" pos="0 0 -0.045" size="0.02 0.07 0.02" rgba="{_GRIPPER_RGBA}"/>'
        f'<geom class="visual" type="cylinder" pos="0 0 -0.09" size="0.03 0.025" rgba="{_GRIPPER_RGBA}"/>'
        '<camera name="wrist" pos="-0.04 0 -0.07" xyaxes="0 1 0 1 0 0" fovy="75"/>'
        + fingers + '</body>')
    equality = '<weld body1="gripper_target" body2="gripper" solref="0.02 1" relpose="0 0 0 1 0 0 0"/>'
    actuators = "".join(
        f'<position name="finger_{side}" joint="finger_{side}" kp="1000" '
        f'ctrlrange="{FINGER_CLOSED_TARGET} {FINGER_OPEN}" forcerange="-15 15"/>'
        for side in ("left", "right"))
    return mocap, gripper, equality, actuators


def sanitize_action(action: jax.Array, previous_gripper: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Clip a (7,) action to [-1, 1]; a non-finite action becomes a no-op (hold pose, keep gripper command).

    Returns (action, invalid) where ``invalid`` is a bool scalar.
    """
    invalid = ~jnp.all(jnp.isfinite(action))
    noop = jnp.zeros(7, action.dtype).at[6].set(previous_gripper)
    action = jnp.where(invalid, noop, jnp.clip(jnp.nan_to_num(action), -1.0, 1.0))
    return action, invalid


def apply_action(data: mjx.Data, action: jax.Array, gripper_body: int, target_mocap: int) -> mjx.Data:
    """Set the mocap target to the current pose + the (clipped, finite) action's delta, and the finger targets."""
    position = data.xpos[gripper_body]
    orientation = data.xquat[gripper_body]
    target_position = position + POSITION_SCALE * action[:3]
    delta = rotations.axis_angle_to_quat(ROTATION_SCALE * action[3:6])
    target_orientation = rotations.quat_mul(delta, orientation)
    target_orientation = target_orientation / jnp.linalg.norm(target_orientation)
    finger_target = FINGER_OPEN * (1.0 - action[6]) / 2.0 + FINGER_CLOSED_TARGET * (1.0 + action[6]) / 2.0
    return data.replace(
        mocap_pos=data.mocap_pos.at[target_mocap].set(target_position),
        mocap_quat=data.mocap_quat.at[target_mocap].set(target_orientation),
        ctrl=jnp.full_like(data.ctrl, finger_target),
    )


def orientation_feature(quat: jax.Array) -> jax.Array:
    """(4,) gripper quaternion -> (3,) axis-angle, continuous around the pointing-down poses.

    Pointing down is a half turn, where the usual w ≥ 0 convention (robosuite's ``quat2axisangle``, hence
    LIBERO's state) jumps between ≈(+π, 0, 0) and ≈(−π, 0, 0) with the smallest wobble. We instead take the
    quaternion's sign nearer to ``POINTING_DOWN``, so the feature only jumps for a hand pointing up.
    """
    quat = jnp.where(jnp.dot(quat, jnp.asarray(POINTING_DOWN)) < 0, -quat, quat)
    return rotations.quat_to_axis_angle(quat, shortest=False)


def proprioception(data: mjx.Data, gripper_body: int, finger_qpos_adr: tuple[int, int]) -> jax.Array:
    """(8,) float32: TCP position (3), orientation as axis-angle (3, `orientation_feature`), finger positions
    (+left, −right) (2).

    The finger sign convention matches LIBERO's ``robot0_gripper_qpos`` (≈ (+0.04, −0.04) when open).
    """
    left, right = finger_qpos_adr
    return jnp.concatenate([
        data.xpos[gripper_body],
        orientation_feature(data.xquat[gripper_body]),
        jnp.stack([data.qpos[left], -data.qpos[right]]),
    ]).astype(jnp.float32)
