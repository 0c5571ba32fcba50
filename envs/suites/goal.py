"""LIBERO-Goal: one fixed scene, ten goals; only the instruction says which.

The scene (jittered per episode): a wooden cabinet with three drawers, a stove with a knob, a wine rack, and on
the table a black bowl, a plate, a wine bottle and a cream cheese box. Every task starts from the same
distribution of layouts (all drawers closed, the stove off), so a policy that ignores the instruction solves
about one task in ten.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene
from envs.suites import kitchen
from envs.suites.base import (
    AT,
    GRASP_CENTRE,
    IN,
    ON,
    OPEN,
    PLACE_CLEARANCE,
    TURN_ON,
    FreeObject,
    Goal,
    Layout,
    Region,
    SuiteSpec,
    Task,
    black_bowl,
)

WINE_BOTTLE = scene.Item("wine_bottle", "cylinder", (0.03, 0.03, 0.1), (0.2, 0.05, 0.1, 1), mass=0.2,
                         decoration='<geom class="visual" type="cylinder" pos="0 0 0.03" size="0.0305 0.03" '
                                    'rgba="0.9 0.85 0.7 1"/>')
CREAM_CHEESE = scene.Item("cream_cheese", "box", (0.04, 0.028, 0.018), (0.55, 0.75, 0.95, 1))

OBJECTS = (
    black_bowl("bowl", base_class="support"),
    FreeObject("plate", scene.free_plate("plate"), GRASP_CENTRE, grasp_height=0.0, bottom=0.0,
               push_half_width=scene.PLATE_RADIUS / np.sqrt(2.0) * 1.15),
    FreeObject("wine_bottle", WINE_BOTTLE.xml(), GRASP_CENTRE, grasp_height=WINE_BOTTLE.half[2] - 0.02,
               bottom=WINE_BOTTLE.half[2]),
    FreeObject("cream_cheese", CREAM_CHEESE.xml(), GRASP_CENTRE, grasp_height=-CREAM_CHEESE.half[2] + 0.028,
               bottom=CREAM_CHEESE.half[2], grasp_axis=1),
)
OBJECT_HOME = np.array([[0.12, -0.1], [-0.03, 0.0], [0.15, -0.33], [0.15, 0.1]], np.float32)
OBJECT_HEIGHT = np.array([0.0, 0.0, WINE_BOTTLE.half[2], CREAM_CHEESE.half[2]], np.float32)

FIXTURES = (kitchen.cabinet(), kitchen.stove(), kitchen.wine_rack())
FIXTURE_HOME = np.array([[-0.33, -0.2], [-0.25, 0.2], [0.15, 0.33]], np.float32)
FIXTURE_JITTER, OBJECT_JITTER, MAX_YAW = 0.01, 0.015, 0.3

# The most contacts that can touch at once (MJX keeps the most penetrating ones; each contact costs four solver
# rows whether it touches or not, `scene.contact_points`): every free body resting on one support (4 × 4), one of
# them resting on another (the bowl on the plate or in a drawer, 4), both fingers on a grasped body (8) and the
# hand on a fixture (4). Expert episodes peak at 24 (bench/results/envs_cpu.md); the default 64 only adds rows.
CONTACT_POINTS = 32

_ON_TABLE = 0.012  # release height above a table-level target's origin
_ON_CABINET = kitchen.CABINET_TOP + PLACE_CLEARANCE
_ON_STOVE = kitchen.STOVE_TOP + PLACE_CLEARANCE

TASKS = (
    Task("open the middle drawer of the cabinet", (Goal(OPEN, "drawer_middle_joint"),)),
    Task("put the bowl on the stove", (Goal(IN, "bowl", "stove_cook", _ON_STOVE),)),
    Task("put the wine bottle on top of the cabinet", (Goal(IN, "wine_bottle", "cabinet_top", _ON_CABINET),)),
    Task("open the top drawer and put the bowl inside",
         (Goal(OPEN, "drawer_top_joint"),
          Goal(IN, "bowl", "drawer_top", kitchen.drawer_place_height(2) + PLACE_CLEARANCE,
               place_offset=kitchen.DRAWER_PLACE_OFFSET))),
    Task("put the bowl on top of the cabinet", (Goal(IN, "bowl", "cabinet_top", _ON_CABINET),)),
    Task("push the plate to the front of the stove", (Goal(AT, "plate", "stove_front", push=True),)),
    Task("put the cream cheese in the bowl",
         (Goal(IN, "cream_cheese", "bowl_inside", scene.BOWL_BASE_THICKNESS + PLACE_CLEARANCE),)),
    Task("turn on the stove", (Goal(TURN_ON, "stove_knob_joint"),)),
    Task("put the bowl on the plate", (Goal(ON, "bowl", "plate", 2 * scene.PLATE_HALF_HEIGHT + PLACE_CLEARANCE),)),
    Task("put the wine bottle on the rack", (Goal(IN, "wine_bottle", "wine_rack", kitchen.RACK_TOP + PLACE_CLEARANCE),)),
)


def sample_layout(rng: jax.Array, task_id: jax.Array) -> Layout:
    """The same scene for every task: fixtures ±1 cm, objects ±1.5 cm, yaw ±0.3 rad (the plate not turned)."""
    del task_id
    fixture_key, object_key, yaw_key = jax.random.split(rng, 3)
    fixture_xy = FIXTURE_HOME + jax.random.uniform(fixture_key, FIXTURE_HOME.shape, minval=-FIXTURE_JITTER,
                                                   maxval=FIXTURE_JITTER)
    object_xy = OBJECT_HOME + jax.random.uniform(object_key, OBJECT_HOME.shape, minval=-OBJECT_JITTER,
                                                 maxval=OBJECT_JITTER)
    yaw = jax.random.uniform(yaw_key, (len(OBJECTS),), minval=-MAX_YAW, maxval=MAX_YAW).at[1].set(0.0)
    return Layout(jnp.concatenate([object_xy, jnp.asarray(OBJECT_HEIGHT)[:, None] + 0.001], axis=1), yaw,
                  jnp.concatenate([fixture_xy, jnp.zeros((len(FIXTURES), 1))], axis=1))


SUITE = SuiteSpec(
    name="goal",
    max_steps=300,
    static_xml=scene.table() + scene.contact_points(CONTACT_POINTS),
    fixtures=FIXTURES,
    objects=OBJECTS,
    tasks=TASKS,
    sample_layout=sample_layout,
    object_regions=(Region("bowl_inside", "bowl", (0.0, 0.0, 0.035), (0.04, 0.04, 0.035)),),
)
