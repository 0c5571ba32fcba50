"""Cameras rendered in JAX by casting one ray per pixel against the scene's primitives.

Why our own ray caster rather than ``mjx.ray``: ``mjx.ray`` has no cylinder intersection and returns no surface
normal (needed for shading). Here each visible geom (groups 0–2: planes, boxes, cylinders, spheres) is
intersected analytically in its own frame, the nearest hit per pixel wins, and the pixel gets the geom's colour
times a Lambert term from one directional light plus a little view-facing fill. Everything is static-shaped, so
it runs inside the jitted env step and vmaps over environments.

Cost: (pixels × visible geoms) intersection tests per camera, a few tens of FLOPs each.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

_EPS = 1e-6
_BACKGROUND = np.array([0.78, 0.84, 0.9], np.float32)
_LIGHT_TOWARD = np.array([0.25, -0.3, 1.0], np.float32) / np.linalg.norm([0.25, -0.3, 1.0])
_VISIBLE_GROUPS = (0, 1, 2)
_SUPPORTED = {
    mujoco.mjtGeom.mjGEOM_PLANE: "plane",
    mujoco.mjtGeom.mjGEOM_BOX: "box",
    mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
    mujoco.mjtGeom.mjGEOM_SPHERE: "sphere",
}


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera of the model: its id, image size, and per-pixel ray directions in the camera frame."""

    camera_id: int
    height: int
    width: int
    directions: np.ndarray  # (H*W, 3) unit vectors, MuJoCo camera frame (looks along −z, y up)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, name: str, height: int, width: int) -> Camera:
        camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if camera_id < 0:
            raise ValueError(f"no camera named {name!r}")
        tan_half = np.tan(np.deg2rad(model.cam_fovy[camera_id]) / 2)
        rows = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * tan_half
        cols = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tan_half * width / height
        x, y = np.meshgrid(cols, rows)
        directions = np.stack([x, y, -np.ones_like(x)], -1).reshape(-1, 3)
        directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
        return cls(camera_id, height, width, directions.astype(np.float32))


@dataclasses.dataclass(frozen=True)
class SceneGeoms:
    """Static description of the visible geoms, grouped by primitive type."""

    ids: dict[str, np.ndarray]  # type name -> (G_t,) geom ids
    sizes: dict[str, np.ndarray]  # type name -> (G_t, 3)
    colour_by_geom: np.ndarray  # (ngeom, 3) RGB in [0, 1]

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> SceneGeoms:
        ids, sizes = {}, {}
        visible = np.isin(model.geom_group, _VISIBLE_GROUPS) & (model.geom_rgba[:, 3] > 0)
        for geom_type, type_name in _SUPPORTED.items():
            selected = np.flatnonzero(visible & (model.geom_type == geom_type))
            if selected.size:
                ids[type_name] = selected
                sizes[type_name] = model.geom_size[selected].astype(np.float32)
        return cls(ids, sizes, model.geom_rgba[:, :3].astype(np.float32))


def _to_local(origin, directions, centres, rotations):
    """Ray origin (3,) and directions (R, 3) expressed in each geom's frame: (G, 3) and (R, G, 3)."""
    local_origin = jnp.einsum("gji,gj->gi", rotations, origin[None] - centres)
    local_directions = jnp.einsum("gji,rj->rgi", rotations, directions)
    return local_origin, local_directions


def _safe_reciprocal(x):
    return 1.0 / jnp.where(jnp.abs(x) < _EPS, jnp.where(x < 0, -_EPS, _EPS), x)


def _hit_boxes(o, d, half):
    """Slab test. o (G,3), d (R,G,3), half (G,3) -> distance (R,G) (inf on miss), local normal (R,G,3)."""
    inv = _safe_reciprocal(d)
    t_low = (-half - o) * inv
    t_high = (half - o) * inv
    t_entry = jnp.minimum(t_low, t_high)
    near = jnp.max(t_entry, axis=-1)
    far = jnp.min(jnp.maximum(t_low, t_high), axis=-1)
    hit = (near <= far) & (near > _EPS)
    axis = jax.nn.one_hot(jnp.argmax(t_entry, axis=-1), 3)
    normal = -jnp.sign(d) * axis
    return jnp.where(hit, near, jnp.inf), normal


def _hit_cylinders(o, d, size):
    """Upright cylinders (radius, half height) in their frames; same shapes as `_hit_boxes`."""
    radius, half_height = size[:, 0], size[:, 1]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2.0 * (o[:, 0] * d[..., 0] + o[:, 1] * d[..., 1])
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - radius**2
    disc = b * b - 4.0 * a * c
    t_side = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / (2.0 * jnp.maximum(a, _EPS))
    z_side = o[:, 2] + t_side * d[..., 2]
    side_ok = (disc >= 0) & (a > _EPS) & (t_side > _EPS) & (jnp.abs(z_side) <= half_height)
    cap_z = jnp.where(o[:, 2] > 0, half_height, -half_height)  # the cap facing the ray origin
    t_cap = (cap_z - o[:, 2]) * _safe_reciprocal(d[..., 2])
    cap_x = o[:, 0] + t_cap * d[..., 0]
    cap_y = o[:, 1] + t_cap * d[..., 1]
    cap_ok = (t_cap > _EPS) & (cap_x**2 + cap_y**2 <= radius**2) & (jnp.abs(o[:, 2]) > half_height)
    t_side = jnp.where(side_ok, t_side, jnp.inf)
    t_cap = jnp.where(cap_ok, t_cap, jnp.inf)
    use_side = t_side < t_cap
    side_point = o[None] + t_side[..., None] * d
    side_normal = side_point * jnp.array([1.0, 1.0, 0.0]) / radius[:, None]
    cap_normal = jnp.zeros_like(d).at[..., 2].set(jnp.sign(cap_z))
    return jnp.minimum(t_side, t_cap), jnp.where(use_side[..., None], side_normal, cap_normal)


def _hit_spheres(o, d, size):
    radius = size[:, 0]
    b = jnp.sum(o[None] * d, axis=-1)
    c = jnp.sum(o * o, axis=-1) - radius**2
    disc = b * b - c
    t = -b - jnp.sqrt(jnp.maximum(disc, 0.0))
    hit = (disc >= 0) & (t > _EPS)
    normal = (o[None] + t[..., None] * d) / radius[:, None]
    return jnp.where(hit, t, jnp.inf), normal


def _hit_planes(o, d, size):
    """Planes z = 0 seen from their front side; half extents size[:2] (0 = infinite)."""
    t = -o[:, 2] * _safe_reciprocal(d[..., 2])
    x = o[:, 0] + t * d[..., 0]
    y = o[:, 1] + t * d[..., 1]
    inside = ((size[:, 0] <= 0) | (jnp.abs(x) <= size[:, 0])) & ((size[:, 1] <= 0) | (jnp.abs(y) <= size[:, 1]))
    hit = (t > _EPS) & (o[:, 2] > 0) & inside
    normal = jnp.zeros_like(d).at[..., 2].set(1.0)
    return jnp.where(hit, t, jnp.inf), normal


_HIT = {"plane": _hit_planes, "box": _hit_boxes, "cylinder": _hit_cylinders, "sphere": _hit_spheres}


def cast_rays(geoms: SceneGeoms, origin: jax.Array, directions: jax.Array, data: mjx.Data):
    """Nearest visible hit of each ray: (origin (3,), directions (R, 3) unit, world frame) ->
    distance (R,) (inf on miss), geom id (R,) (−1 on miss), unit world normal (R, 3)."""
    distances, local_normals, rotations = [], [], []
    for type_name, ids in geoms.ids.items():
        rotation = data.geom_xmat[ids]
        local_origin, local_directions = _to_local(origin, directions, data.geom_xpos[ids], rotation)
        distance, local_normal = _HIT[type_name](local_origin, local_directions, jnp.asarray(geoms.sizes[type_name]))
        distances.append(distance)
        local_normals.append(local_normal)
        rotations.append(rotation)
    distance = jnp.concatenate(distances, axis=1)  # (R, G)
    nearest = jnp.argmin(distance, axis=1)  # (R,)
    nearest_distance = jnp.min(distance, axis=1)
    local_normal = jnp.take_along_axis(jnp.concatenate(local_normals, 1), nearest[:, None, None], 1)[:, 0]
    normal = jnp.einsum("rij,rj->ri", jnp.concatenate(rotations, 0)[nearest], local_normal)
    all_ids = jnp.asarray(np.concatenate(list(geoms.ids.values())))
    geom_id = jnp.where(jnp.isfinite(nearest_distance), all_ids[nearest], -1)
    return nearest_distance, geom_id, normal


def camera_rays(camera: Camera, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """The camera's ray origin (3,) and per-pixel unit directions (H*W, 3) in the world frame."""
    return data.cam_xpos[camera.camera_id], jnp.asarray(camera.directions) @ data.cam_xmat[camera.camera_id].T


def render(geoms: SceneGeoms, camera: Camera, data: mjx.Data) -> jax.Array:
    """One camera image, (H, W, 3) uint8, of the scene in ``data`` (kinematics must be up to date)."""
    origin, directions = camera_rays(camera, data)
    _, geom_id, normal = cast_rays(geoms, origin, directions, data)
    colour = jnp.asarray(geoms.colour_by_geom)[geom_id]
    lambert = jnp.maximum(normal @ jnp.asarray(_LIGHT_TOWARD), 0.0)
    facing = jnp.maximum(-jnp.sum(normal * directions, axis=-1), 0.0)
    shaded = colour * (0.3 + 0.55 * lambert + 0.2 * facing)[:, None]
    pixels = jnp.where((geom_id >= 0)[:, None], shaded, jnp.asarray(_BACKGROUND))
    image = jnp.clip(pixels * 255.0 + 0.5, 0, 255).astype(jnp.uint8)
    return image.reshape(camera.height, camera.width, 3)
