"""The WidowX-like arm: kinematics against MuJoCo C (float64), the inverse kinematics, and the controller's
tracking of commanded end-effector deltas in MuJoCo C and in MJX."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from rotations import rotation_matrix

from envs import robot, scene, widowx

# What the controller must achieve per 5 Hz control step for deltas up to half the action range (2.5 cm, 0.25 rad):
# the TCP ends within these of the commanded pose (measured: ~1 mm, ~0.01 rad).
TRACKING_POSITION_TOLERANCE = 0.004  # m
TRACKING_ROTATION_TOLERANCE = 0.03  # rad
SUBSTEPS = 40  # 0.2 s control step / 5 ms physics step


@functools.cache
def _arm_model() -> mujoco.MjModel:
    arm, actuators = widowx.arm_xml()
    return mujoco.MjModel.from_xml_string(scene.assemble("arm", scene.table(), "", arm, "", "", actuators, 0.005))


def _random_joints(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0.6 * widowx.JOINT_LOWER, 0.6 * widowx.JOINT_UPPER)


def _rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1.0, 1.0)))


def test_forward_kinematics_and_jacobian_match_mujoco():
    model = _arm_model()
    data = mujoco.MjData(model)
    tcp = model.body("gripper").id
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(5):
            q = _random_joints(rng)
            data.qpos[:6] = q
            mujoco.mj_forward(model, data)
            kinematics = widowx.forward_kinematics(jnp.asarray(q, jnp.float64))
            np.testing.assert_allclose(kinematics.tcp_position, data.xpos[tcp], atol=1e-12)
            np.testing.assert_allclose(kinematics.tcp_rotation, data.xmat[tcp].reshape(3, 3), atol=1e-12)
            arm_joints = [model.joint(name).id for name in widowx.JOINTS]
            np.testing.assert_allclose(kinematics.joint_origins, data.xanchor[arm_joints], atol=1e-12)
            np.testing.assert_allclose(kinematics.joint_axes, data.xaxis[arm_joints], atol=1e-12)
            linear, angular = np.zeros((3, model.nv)), np.zeros((3, model.nv))
            mujoco.mj_jacBody(model, data, linear, angular, tcp)
            np.testing.assert_allclose(widowx.jacobian(kinematics), np.concatenate([linear, angular])[:, :6],
                                       atol=1e-12)


def test_tcp_frame_follows_the_floating_grippers_convention():
    """Pointing down with the fingers along world y is R_z(π) R_x(π) (`envs.robot`): the home pose is that."""
    kinematics = widowx.forward_kinematics(jnp.asarray(widowx.home_joints()))
    np.testing.assert_allclose(kinematics.tcp_position, widowx.HOME_TCP, atol=1e-4)
    pointing_down = np.diag([1.0, -1.0, -1.0])  # R_x(π), robot.POINTING_DOWN = (0, 1, 0, 0)
    expected = np.diag([-1.0, -1.0, 1.0]) @ pointing_down  # R_z(π) R_x(π)
    np.testing.assert_allclose(kinematics.tcp_rotation, expected, atol=1e-4)
    np.testing.assert_allclose(widowx.robot_pointing_down(np.pi / 2), expected, atol=1e-12)


def test_inverse_kinematics_reaches_reachable_poses():
    rng = np.random.default_rng(1)
    solve = jax.jit(functools.partial(widowx.solve_ik, iterations=30))
    for _ in range(5):
        goal = _random_joints(rng) * 0.8
        start = np.clip(goal + rng.normal(0, 0.15, 6), widowx.JOINT_LOWER, widowx.JOINT_UPPER)
        target = widowx.forward_kinematics(jnp.asarray(goal, jnp.float32))
        solution = solve(jnp.asarray(start, jnp.float32), target.tcp_position, target.tcp_rotation)
        reached = widowx.forward_kinematics(solution)
        np.testing.assert_allclose(reached.tcp_position, target.tcp_position, atol=2e-4)
        assert _rotation_angle(np.asarray(reached.tcp_rotation), np.asarray(target.tcp_rotation)) < 2e-3
        assert np.all(solution >= widowx.JOINT_LOWER - 1e-6) and np.all(solution <= widowx.JOINT_UPPER + 1e-6)


def test_controller_tracks_commanded_deltas_in_mujoco():
    """Commanded TCP deltas (world-frame translation and rotation vector, `robot`'s scaling) are reached within
    one control step of MuJoCo C physics, from the IK's joint targets."""
    model = _arm_model()
    data = mujoco.MjData(model)
    tcp = model.body("gripper").id
    home = widowx.home_joints()
    data.qpos[:6], data.ctrl[:6], data.ctrl[6:] = home, home, widowx.FINGER_OPEN
    mujoco.mj_forward(model, data)
    solve = jax.jit(widowx.solve_ik)
    rng = np.random.default_rng(2)
    for _ in range(12):
        action = rng.uniform(-0.5, 0.5, 6)
        target_position = data.xpos[tcp] + robot.POSITION_SCALE * action[:3]
        target_rotation = rotation_matrix(robot.ROTATION_SCALE * action[3:]) @ data.xmat[tcp].reshape(3, 3)
        data.ctrl[:6] = np.asarray(solve(jnp.asarray(data.qpos[:6], jnp.float32),
                                         jnp.asarray(target_position, jnp.float32),
                                         jnp.asarray(target_rotation, jnp.float32)))
        for _ in range(SUBSTEPS):
            mujoco.mj_step(model, data)
        assert np.linalg.norm(data.xpos[tcp] - target_position) < TRACKING_POSITION_TOLERANCE
        assert _rotation_angle(data.xmat[tcp].reshape(3, 3), target_rotation) < TRACKING_ROTATION_TOLERANCE
