"""LIBERO-Spatial: two identical black bowls; the instruction names one by its spatial relation.

All tasks share one fixture layout (plate, ramekin, cookie box, stove, a wooden cabinet with its top drawer
open), jittered per episode. Ten *anchors* are places a bowl can stand ("between the plate and the ramekin", "on
the stove", ...), each an affine function of the fixture positions. Task k puts the target bowl at anchor k and
the other bowl at a different anchor, so only the relation tells them apart. Goal: On(target bowl, plate).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene
from envs.suites.base import ON, PLACE_CLEARANCE, Fixture, Goal, Layout, SuiteSpec, Task, black_bowl

RAMEKIN_RADIUS, RAMEKIN_HEIGHT = 0.045, 0.05
COOKIE_BOX_HALF = (0.07, 0.085, 0.025)
STOVE_HALF = (0.09, 0.09, 0.012)
CABINET_HALF = (0.1, 0.13, 0.11)
DRAWER_FLOOR_TOP = 0.13  # height of the open top drawer's inner floor
DRAWER_CENTRE_X = CABINET_HALF[0] + 0.085  # drawer centre, in front of the cabinet (+x faces the agent camera)


def _ramekin() -> str:
    return scene.fixture_body("ramekin", scene.round_solid(
        "ramekin_geom", (0, 0, RAMEKIN_HEIGHT / 2), RAMEKIN_RADIUS, RAMEKIN_HEIGHT / 2, (0.93, 0.86, 0.7, 1),
        "static"))


def _cookie_box() -> str:
    hx, hy, hz = COOKIE_BOX_HALF
    return scene.fixture_body("cookie_box", scene.box("cookie_box_geom", (0, 0, hz), COOKIE_BOX_HALF,
                                                      (0.9, 0.62, 0.25, 1), "static")
                              + f'<geom class="visual" type="box" pos="0 0 {2 * hz + 0.0005}" '
                                f'size="{hx * 0.9} {hy * 0.35} 0.0005" rgba="0.7 0.15 0.1 1"/>')


def _stove() -> str:
    hz = STOVE_HALF[2]
    return scene.fixture_body("stove", scene.box("stove_geom", (0, 0, hz), STOVE_HALF, (0.22, 0.22, 0.24, 1), "static")
                              + f'<geom class="visual" type="cylinder" pos="0 0 {2 * hz + 0.001}" size="0.055 0.001" '
                                'rgba="0.55 0.12 0.08 1"/>')


def _cabinet() -> str:
    hx, hy, hz = CABINET_HALF
    wood, dark = (0.55, 0.36, 0.2, 1), (0.4, 0.25, 0.13, 1)
    drawer_half_x, drawer_half_y, wall = 0.085, 0.115, 0.005
    floor_z = DRAWER_FLOOR_TOP - wall
    geoms = [
        scene.box("cabinet_body", (0, 0, hz), CABINET_HALF, wood, "static"),
        scene.box("drawer_floor", (DRAWER_CENTRE_X, 0, floor_z), (drawer_half_x, drawer_half_y, wall), dark, "static"),
        scene.box("drawer_front", (DRAWER_CENTRE_X + drawer_half_x, 0, DRAWER_FLOOR_TOP + 0.01),
                  (wall, drawer_half_y, 0.015), wood, "static"),
        scene.box("drawer_left", (DRAWER_CENTRE_X, drawer_half_y, DRAWER_FLOOR_TOP + 0.01),
                  (drawer_half_x, wall, 0.015), wood, "static"),
        scene.box("drawer_right", (DRAWER_CENTRE_X, -drawer_half_y, DRAWER_FLOOR_TOP + 0.01),
                  (drawer_half_x, wall, 0.015), wood, "static"),
        (f'<geom class="visual" type="box" pos="{hx + 0.002} 0 {hz * 0.55}" size="0.002 {hy * 0.85} 0.035" '
         f'rgba="{" ".join(map(str, dark))}"/>'),  # the closed lower drawer's front
    ]
    return scene.fixture_body("cabinet", "".join(geoms))


FIXTURES = (
    Fixture("plate", scene.plate("plate")),
    Fixture("ramekin", _ramekin()),
    Fixture("cookie_box", _cookie_box()),
    Fixture("stove", _stove()),
    Fixture("cabinet", _cabinet()),
)
FIXTURE_HOME = np.array([[0.16, -0.12], [0.16, 0.2], [-0.08, -0.28], [-0.08, 0.28], [-0.4, 0.0]], np.float32)
_PLATE, _RAMEKIN, _COOKIE, _STOVE, _CABINET = range(5)


def _anchor(weights: dict[int, float], offset=(0.0, 0.0), height: float = 0.0):
    row = np.zeros(len(FIXTURES), np.float32)
    for fixture, weight in weights.items():
        row[fixture] = weight
    return row, np.array([*offset, height], np.float32)


# (relation phrase, anchor); anchor k is the target's place in task k.
_RELATIONS = (
    ("between the plate and the ramekin", _anchor({_PLATE: 0.5, _RAMEKIN: 0.5})),
    ("next to the ramekin", _anchor({_RAMEKIN: 1.0}, (0.0, 0.135))),
    ("from table center", _anchor({}, (-0.03, 0.03))),
    ("on the cookie box", _anchor({_COOKIE: 1.0}, height=2 * COOKIE_BOX_HALF[2])),
    ("in the top drawer of the wooden cabinet", _anchor({_CABINET: 1.0}, (DRAWER_CENTRE_X, 0.0), DRAWER_FLOOR_TOP)),
    ("on the ramekin", _anchor({_RAMEKIN: 1.0}, height=RAMEKIN_HEIGHT)),
    ("next to the cookie box", _anchor({_COOKIE: 1.0}, (0.16, -0.02))),
    ("on the stove", _anchor({_STOVE: 1.0}, height=2 * STOVE_HALF[2])),
    ("next to the plate", _anchor({_PLATE: 1.0}, (0.16, -0.02))),
    ("on the wooden cabinet", _anchor({_CABINET: 1.0}, height=2 * CABINET_HALF[2])),
)
ANCHOR_WEIGHTS = np.stack([anchor[0] for _, anchor in _RELATIONS])  # (A, F)
ANCHOR_OFFSETS = np.stack([anchor[1] for _, anchor in _RELATIONS])  # (A, 3)
# The other bowl's anchor in each task: never one the instruction could also describe.
DISTRACTOR_ANCHOR = np.array([1, 2, 6, 8, 5, 2, 1, 0, 3, 7], np.int32)

FIXTURE_JITTER, BOWL_JITTER = 0.01, 0.01


def sample_layout(rng: jax.Array, task_id: jax.Array) -> Layout:
    """Fixture jitter ±1 cm, bowl jitter ±1 cm around their anchors, uniform bowl yaw."""
    fixture_key, bowl_key, yaw_key = jax.random.split(rng, 3)
    fixture_xy = FIXTURE_HOME + jax.random.uniform(fixture_key, FIXTURE_HOME.shape, minval=-FIXTURE_JITTER,
                                                   maxval=FIXTURE_JITTER)
    fixture_position = jnp.concatenate([fixture_xy, jnp.zeros((len(FIXTURES), 1))], axis=1)
    anchors = jnp.stack([task_id, jnp.asarray(DISTRACTOR_ANCHOR)[task_id]])
    weights, offsets = jnp.asarray(ANCHOR_WEIGHTS)[anchors], jnp.asarray(ANCHOR_OFFSETS)[anchors]
    base = weights @ fixture_position + offsets
    jitter = jax.random.uniform(bowl_key, (2, 2), minval=-BOWL_JITTER, maxval=BOWL_JITTER)
    bowl_position = base.at[:, :2].add(jitter).at[:, 2].add(0.001)
    bowl_yaw = jax.random.uniform(yaw_key, (2,), maxval=2 * np.pi)
    return Layout(bowl_position, bowl_yaw, fixture_position)


SUITE = SuiteSpec(
    name="spatial",
    max_steps=220,
    static_xml=scene.table(),
    fixtures=FIXTURES,
    objects=(black_bowl("bowl_target"), black_bowl("bowl_other")),
    tasks=tuple(
        Task(f"pick up the black bowl {phrase} and place it on the plate",
             (Goal(ON, "bowl_target", "plate", place_height=2 * scene.PLATE_HALF_HEIGHT + PLACE_CLEARANCE),))
        for phrase, _ in _RELATIONS),
    sample_layout=sample_layout,
)
