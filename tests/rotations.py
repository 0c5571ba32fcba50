"""Rotation vectors as matrices in float64 NumPy (Rodrigues' formula): the tests' reference for the WidowX
controller's commanded rotations, independent of the JAX code under test."""

from __future__ import annotations

import numpy as np


def rotation_matrix(rotvec: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (axis × angle, radians) -> (3, 3) rotation matrix."""
    angle = np.linalg.norm(rotvec)
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew
