"""LIBERO-10 (Long): ten two-step tasks over ~500 steps, each the conjunction of two goals.

One MJCF holds every fixture and object of the ten tasks; each task places the ones it uses (its goal objects
and a few distractors) on the table, jittered, and parks the rest far out of view (fixtures are mocap bodies, so
parking them is free). The expert achieves the two goals in order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene
from envs.suites import kitchen
from envs.suites import object as object_suite
from envs.suites.base import (
    AT,
    CLOSE,
    GRASP_CENTRE,
    IN,
    ON,
    PLACE_CLEARANCE,
    TURN_ON,
    Fixture,
    FreeObject,
    Goal,
    Layout,
    Region,
    SuiteSpec,
    Task,
    black_bowl,
)


def _mug(name: str, rgba, stripe_rgba) -> scene.Item:
    handle = (f'<geom class="visual" type="box" pos="0.045 0 0.005" size="0.01 0.006 0.025" '
              f'rgba="{" ".join(map(str, rgba))}"/>'
              f'<geom class="visual" type="cylinder" pos="0 0 0.02" size="0.0355 0.012" '
              f'rgba="{" ".join(map(str, stripe_rgba))}"/>')
    return scene.Item(name, "cylinder", (0.035, 0.035, 0.045), rgba, decoration=handle)


def _moka_pot(name: str) -> scene.Item:
    top = ('<geom class="visual" type="cylinder" pos="0 0 0.05" size="0.018 0.008" rgba="0.15 0.15 0.15 1"/>'
           '<geom class="visual" type="box" pos="0.038 0 0.02" size="0.012 0.005 0.004" rgba="0.15 0.15 0.15 1"/>')
    return scene.Item(name, "cylinder", (0.03, 0.03, 0.045), (0.7, 0.7, 0.72, 1), decoration=top)


_GROCERIES = {item.name: item for item in object_suite.ITEMS}
ITEMS = (
    *(_GROCERIES[n] for n in ("alphabet_soup", "tomato_sauce", "cream_cheese", "butter", "chocolate_pudding")),
    _moka_pot("moka_pot_1"), _moka_pot("moka_pot_2"),
    _mug("white_mug", (0.95, 0.95, 0.95, 1), (0.95, 0.95, 0.95, 1)),
    _mug("yellow_white_mug", (0.95, 0.95, 0.95, 1), (0.95, 0.8, 0.1, 1)),
)


def _grasp(item: scene.Item) -> FreeObject:
    grasp = object_suite._grasp(item)
    # Mugs: fingers across world y, so the palm's long side enters the microwave along its width.
    axis = 1 if "mug" in item.name else grasp.grasp_axis
    return FreeObject(item.name, grasp.xml, GRASP_CENTRE, grasp.grasp_height, grasp.bottom, grasp_axis=axis)


OBJECTS = (
    *(_grasp(item) for item in ITEMS),
    black_bowl("bowl", base_class="support"),
)
OBJECT_NAMES = tuple(o.name for o in OBJECTS)
OBJECT_HEIGHT = np.array([*(item.half[2] for item in ITEMS), 0.0], np.float32)

_BASKET_REGION_HALF_HEIGHT = 0.07
FIXTURES = (
    Fixture("basket", scene.basket("basket"), regions=(Region(
        "basket", "basket", (0.0, 0.0, _BASKET_REGION_HALF_HEIGHT),
        (scene.BASKET_INNER_HALF, scene.BASKET_INNER_HALF, _BASKET_REGION_HALF_HEIGHT)),)),
    kitchen.stove(),
    kitchen.cabinet(),
    kitchen.microwave(),
    Fixture("plate_left", scene.plate("plate_left"),
            regions=(Region("right_of_plate", "plate_left", (0.0, 0.16, 0.03), (0.05, 0.05, 0.04)),)),
    Fixture("plate_right", scene.plate("plate_right")),
)
FIXTURE_NAMES = tuple(f.name for f in FIXTURES)
JOINT_NAMES = tuple(a.joint for f in FIXTURES for a in f.articulations)

_IN_BASKET = scene.BASKET_FLOOR_THICKNESS + 0.015
_ON_STOVE = kitchen.STOVE_TOP + PLACE_CLEARANCE
_ON_PLATE = 2 * scene.PLATE_HALF_HEIGHT + PLACE_CLEARANCE
_IN_MICROWAVE = kitchen.MICROWAVE_FLOOR + PLACE_CLEARANCE
_MICROWAVE_ENTRY = (0.22, 0.0, 0.0)  # the mug goes in horizontally from 22 cm in front of its place

# (instruction, goals, fixture xy, object xy, initial joint positions)
_TASKS = (
    ("put both the alphabet soup and the tomato sauce in the basket",
     (Goal(IN, "alphabet_soup", "basket", _IN_BASKET), Goal(IN, "tomato_sauce", "basket", _IN_BASKET)),
     {"basket": (-0.08, 0.2)},
     {"alphabet_soup": (0.14, -0.08), "tomato_sauce": (-0.05, -0.22), "cream_cheese": (0.15, -0.26),
      "butter": (0.14, 0.12)}, {}),
    ("put both the cream cheese box and the butter in the basket",
     (Goal(IN, "cream_cheese", "basket", _IN_BASKET), Goal(IN, "butter", "basket", _IN_BASKET)),
     {"basket": (-0.08, 0.2)},
     {"cream_cheese": (0.14, -0.08), "butter": (-0.05, -0.22), "alphabet_soup": (0.15, -0.26),
      "tomato_sauce": (0.14, 0.12)}, {}),
    ("turn on the stove and put the moka pot on it",
     (Goal(TURN_ON, "stove_knob_joint"), Goal(IN, "moka_pot_1", "stove_cook", _ON_STOVE)),
     {"stove": (-0.22, 0.12)},
     {"moka_pot_1": (0.12, -0.15), "cream_cheese": (0.14, 0.05)}, {}),
    ("put the black bowl in the bottom drawer of the cabinet and close it",
     (Goal(IN, "bowl", "drawer_bottom", kitchen.drawer_place_height(0) + PLACE_CLEARANCE,
           place_offset=kitchen.DRAWER_PLACE_OFFSET),
      Goal(CLOSE, "drawer_bottom_joint")),
     {"cabinet": (-0.36, 0.0)},
     {"bowl": (0.12, -0.18), "butter": (0.14, 0.2)}, {"drawer_bottom_joint": kitchen.DRAWER_TRAVEL}),
    ("put the white mug on the left plate and put the yellow and white mug on the right plate",
     (Goal(ON, "white_mug", "plate_left", _ON_PLATE), Goal(ON, "yellow_white_mug", "plate_right", _ON_PLATE)),
     {"plate_left": (-0.12, -0.17), "plate_right": (-0.12, 0.17)},
     {"white_mug": (0.13, 0.12), "yellow_white_mug": (0.13, -0.1)}, {}),
    ("put both moka pots on the stove",
     (Goal(IN, "moka_pot_1", "stove_cook", _ON_STOVE, place_offset=(0.0, -0.045)),
      Goal(IN, "moka_pot_2", "stove_cook", _ON_STOVE, place_offset=(0.0, 0.045))),
     {"stove": (-0.22, 0.0)},
     {"moka_pot_1": (0.12, -0.15), "moka_pot_2": (0.12, 0.15)}, {}),
    ("put the yellow and white mug in the microwave and close it",
     (Goal(IN, "yellow_white_mug", "microwave", _IN_MICROWAVE, entry=_MICROWAVE_ENTRY),
      Goal(CLOSE, "microwave_door_joint")),
     {"microwave": (-0.3, 0.08)},
     {"yellow_white_mug": (0.14, -0.2), "white_mug": (0.16, 0.26)}, {"microwave_door_joint": 1.55}),
    ("put both the alphabet soup and the cream cheese box in the basket",
     (Goal(IN, "alphabet_soup", "basket", _IN_BASKET), Goal(IN, "cream_cheese", "basket", _IN_BASKET)),
     {"basket": (-0.08, 0.2)},
     {"alphabet_soup": (-0.05, -0.22), "cream_cheese": (0.14, -0.08), "tomato_sauce": (0.15, -0.26),
      "butter": (0.14, 0.12)}, {}),
    ("put the white mug on the plate and put the chocolate pudding to the right of the plate",
     (Goal(ON, "white_mug", "plate_left", _ON_PLATE), Goal(AT, "chocolate_pudding", "right_of_plate", 0.012)),
     {"plate_left": (-0.12, -0.06)},
     {"white_mug": (0.13, -0.22), "chocolate_pudding": (0.13, 0.06)}, {}),
    ("put the black bowl on the plate and put the butter in the basket",
     (Goal(ON, "bowl", "plate_left", _ON_PLATE), Goal(IN, "butter", "basket", _IN_BASKET)),
     {"plate_left": (-0.12, -0.2), "basket": (-0.08, 0.2)},
     {"bowl": (0.12, -0.02), "butter": (0.15, 0.2)}, {}),
)


def _placements(names, wanted: dict, row: float) -> np.ndarray:
    xy = kitchen.parked(len(names), row)
    for k, name in enumerate(names):
        if name in wanted:
            xy[k] = wanted[name]
    return xy


FIXTURE_XY = np.stack([_placements(FIXTURE_NAMES, t[2], 3.0) for t in _TASKS])  # (T, F, 2)
OBJECT_XY = np.stack([_placements(OBJECT_NAMES, t[3], 4.0) for t in _TASKS])  # (T, O, 2)
JOINT_POSITION = np.array([[t[4].get(j, 0.0) for j in JOINT_NAMES] for t in _TASKS], np.float32)  # (T, A)
FIXTURE_JITTER, OBJECT_JITTER, MAX_YAW = 0.01, 0.015, 0.3


def sample_layout(rng: jax.Array, task_id: jax.Array) -> Layout:
    """The task's own placement: fixtures ±1 cm, objects ±1.5 cm, yaw ±0.3 rad; unused bodies parked."""
    fixture_key, object_key, yaw_key = jax.random.split(rng, 3)
    fixture_xy = jnp.asarray(FIXTURE_XY)[task_id] + jax.random.uniform(
        fixture_key, FIXTURE_XY.shape[1:], minval=-FIXTURE_JITTER, maxval=FIXTURE_JITTER)
    object_xy = jnp.asarray(OBJECT_XY)[task_id] + jax.random.uniform(
        object_key, OBJECT_XY.shape[1:], minval=-OBJECT_JITTER, maxval=OBJECT_JITTER)
    yaw = jax.random.uniform(yaw_key, (len(OBJECTS),), minval=-MAX_YAW, maxval=MAX_YAW)
    return Layout(jnp.concatenate([object_xy, jnp.asarray(OBJECT_HEIGHT)[:, None] + 0.001], axis=1), yaw,
                  jnp.concatenate([fixture_xy, jnp.zeros((len(FIXTURES), 1))], axis=1),
                  jnp.asarray(JOINT_POSITION)[task_id])


SUITE = SuiteSpec(
    name="long",
    max_steps=520,
    static_xml=scene.table(),
    fixtures=FIXTURES,
    objects=OBJECTS,
    tasks=tuple(Task(instruction, goals) for instruction, goals, *_ in _TASKS),
    sample_layout=sample_layout,
)
