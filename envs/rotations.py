"""Quaternion / axis-angle helpers (MuJoCo convention: quaternions are (w, x, y, z))."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a ⊗ b of (..., 4) quaternions."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def axis_angle_to_quat(rotvec: jax.Array) -> jax.Array:
    """(..., 3) rotation vector (axis × angle) -> (..., 4) unit quaternion; exact at zero."""
    angle = jnp.linalg.norm(rotvec, axis=-1, keepdims=True)
    safe_angle = jnp.where(angle > 1e-9, angle, 1.0)
    axis = jnp.where(angle > 1e-9, rotvec / safe_angle, jnp.zeros_like(rotvec))
    return jnp.concatenate([jnp.cos(angle / 2), axis * jnp.sin(angle / 2)], axis=-1)


def quat_to_axis_angle(q: jax.Array, shortest: bool = True) -> jax.Array:
    """(..., 4) unit quaternion -> (..., 3) rotation vector.

    ``shortest``: the angle is in [0, π] (q and −q are the same rotation; pick w ≥ 0). Otherwise the quaternion
    is taken as given and the angle is in [0, 2π), which is continuous wherever q is (see `envs.robot`).
    """
    if shortest:
        q = jnp.where(q[..., :1] < 0, -q, q)
    sin_half = jnp.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(sin_half, q[..., :1])
    scale = jnp.where(sin_half > 1e-9, angle / jnp.where(sin_half > 1e-9, sin_half, 1.0), 2.0)
    return q[..., 1:] * scale


def quat_to_mat(q: jax.Array) -> jax.Array:
    """(..., 4) unit quaternion -> (..., 3, 3) rotation matrix."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """Rotation by ``yaw`` about world z, (...,) -> (..., 4)."""
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], -1)
