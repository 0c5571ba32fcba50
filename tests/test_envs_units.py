"""Success predicates, rotation helpers and the orientation feature on hand-built inputs (no simulation)."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import predicates, robot, rotations


@pytest.mark.parametrize(
    "subject, support, contact, expected",
    [
        ((0.10, 0.20, 0.05), (0.10, 0.20, 0.00), True, True),  # centred, above, touching
        ((0.12, 0.21, 0.05), (0.10, 0.20, 0.00), True, True),  # 2.2 cm off centre
        ((0.131, 0.20, 0.05), (0.10, 0.20, 0.00), True, False),  # 3.1 cm off centre
        ((0.10, 0.20, 0.05), (0.10, 0.20, 0.00), False, False),  # hovering: no contact
        ((0.10, 0.20, -0.01), (0.10, 0.20, 0.00), True, False),  # below the support
    ],
)
def test_on(subject, support, contact, expected):
    assert bool(predicates.on(jnp.array(subject), jnp.array(support), jnp.array(contact))) is expected


_YAW_90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    "subject, rotation, contact, expected",
    [
        ((0.05, 0.02, 0.03), np.eye(3), True, True),
        ((0.05, 0.02, 0.03), np.eye(3), False, False),  # inside but not touching the container
        ((0.11, 0.00, 0.03), np.eye(3), True, False),  # outside in x (half extent 0.10)
        ((0.00, 0.00, 0.15), np.eye(3), True, False),  # above the region
        ((0.03, 0.08, 0.03), np.eye(3), True, False),  # outside in y (half extent 0.05) ...
        ((0.03, 0.08, 0.03), _YAW_90, True, True),  # ... but inside once the region is turned 90°
    ],
)
def test_inside(subject, rotation, contact, expected):
    centre, half = jnp.array([0.0, 0.0, 0.05]), jnp.array([0.10, 0.05, 0.05])
    result = predicates.inside(jnp.array(subject), centre, jnp.asarray(rotation), half, jnp.array(contact))
    assert bool(result) is expected


def test_axis_angle_round_trip_matches_mujoco():
    rng = np.random.default_rng(0)
    for rotvec in rng.uniform(-2.0, 2.0, (8, 3)):
        expected = np.zeros(4)
        angle = np.linalg.norm(rotvec)
        mujoco.mju_axisAngle2Quat(expected, rotvec / angle, angle)
        quat = np.asarray(rotations.axis_angle_to_quat(jnp.asarray(rotvec)))
        np.testing.assert_allclose(quat, expected, atol=1e-6)
        np.testing.assert_allclose(np.asarray(rotations.quat_to_axis_angle(jnp.asarray(quat))), rotvec, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(rotations.axis_angle_to_quat(jnp.zeros(3))), [1, 0, 0, 0])


def test_quaternion_product_and_matrix_match_mujoco():
    rng = np.random.default_rng(1)
    a, b = (q / np.linalg.norm(q) for q in rng.normal(size=(2, 4)))
    expected_product, expected_matrix = np.zeros(4), np.zeros(9)
    mujoco.mju_mulQuat(expected_product, a, b)
    mujoco.mju_quat2Mat(expected_matrix, a)
    np.testing.assert_allclose(np.asarray(rotations.quat_mul(jnp.asarray(a), jnp.asarray(b))), expected_product,
                               atol=1e-6)
    np.testing.assert_allclose(np.asarray(rotations.quat_to_mat(jnp.asarray(a))).ravel(), expected_matrix, atol=1e-6)


def test_orientation_feature_is_continuous_around_pointing_down():
    """Tilting the pointing-down hand by ±0.01 rad about y moves the feature by about 0.03 (not by 2π)."""
    down = np.array(robot.POINTING_DOWN)
    features = []
    for tilt in (-0.01, 0.01):
        tilt_quat, quat = np.zeros(4), np.zeros(4)
        mujoco.mju_axisAngle2Quat(tilt_quat, np.array([0.0, 1.0, 0.0]), tilt)
        mujoco.mju_mulQuat(quat, tilt_quat, down)
        features.append(np.asarray(robot.orientation_feature(jnp.asarray(quat))))
    assert np.linalg.norm(features[0] - features[1]) < 0.1
    np.testing.assert_allclose(np.asarray(robot.orientation_feature(jnp.asarray(down))), [np.pi, 0, 0], atol=1e-6)


# ----------------------------------------------------------------------------------------------- joint predicates
# A drawer with range [0, 0.2] m: Open from 0.12 m (60 %), Close up to 0.01 m (5 %).
@pytest.mark.parametrize(
    "q, is_open, is_closed",
    [
        (0.0, False, True),
        (0.009, False, True),
        (0.011, False, False),  # ajar: neither
        (0.119, False, False),
        (0.121, True, False),
        (0.2, True, False),
    ],
)
def test_open_and_close_are_fractions_of_the_joint_range(q, is_open, is_closed):
    q, lower, upper = jnp.array(q), jnp.array(0.0), jnp.array(0.2)
    assert bool(predicates.opened(q, lower, upper)) is is_open
    assert bool(predicates.closed(q, lower, upper)) is is_closed


def test_open_and_close_respect_a_nonzero_lower_limit():
    """Range [-1, 1] rad: 60 % is 0.2 rad, 5 % is -0.9 rad."""
    lower, upper = jnp.array(-1.0), jnp.array(1.0)
    opened = lambda q: bool(predicates.opened(jnp.array(q), lower, upper))
    closed = lambda q: bool(predicates.closed(jnp.array(q), lower, upper))
    assert opened(0.25) and not opened(0.15)
    assert closed(-0.95) and not closed(-0.85)
    np.testing.assert_allclose(float(predicates.joint_fraction(jnp.array(0.5), lower, upper)), 0.75)


@pytest.mark.parametrize(
    "angle, on, off",
    [(0.0, False, True), (0.09, False, True), (0.3, False, False), (0.51, True, False), (1.6, True, False)],
)
def test_turn_on_and_off_are_knob_angle_thresholds(angle, on, off):
    lower = jnp.array(0.0)
    assert bool(predicates.turned_on(jnp.array(angle), lower)) is on
    assert bool(predicates.turned_off(jnp.array(angle), lower)) is off
