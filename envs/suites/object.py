"""LIBERO-Object: pick up a named grocery item and place it in the basket.

Ten items (boxes and upright cylinders of distinct sizes and colours). In each episode the task's item and five
randomly chosen others stand in six table slots (shuffled, jittered, random yaw); the remaining four are parked
far behind the agent camera. Goal: In(item, basket).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene
from envs.suites.base import GRASP_CENTRE, IN, Fixture, FreeObject, Goal, Layout, Region, SuiteSpec, Task

ITEMS = (
    scene.Item("alphabet_soup", "cylinder", (0.033, 0.033, 0.04), (0.85, 0.15, 0.12, 1)),
    scene.Item("cream_cheese", "box", (0.04, 0.028, 0.018), (0.55, 0.75, 0.95, 1)),
    scene.Item("salad_dressing", "cylinder", (0.024, 0.024, 0.07), (0.35, 0.75, 0.25, 1)),
    scene.Item("bbq_sauce", "cylinder", (0.026, 0.026, 0.06), (0.3, 0.16, 0.07, 1)),
    scene.Item("ketchup", "box", (0.028, 0.018, 0.065), (0.95, 0.1, 0.45, 1)),
    scene.Item("tomato_sauce", "cylinder", (0.032, 0.032, 0.03), (0.98, 0.5, 0.1, 1)),
    scene.Item("butter", "box", (0.04, 0.02, 0.016), (0.98, 0.92, 0.35, 1)),
    scene.Item("milk", "box", (0.03, 0.03, 0.07), (0.97, 0.97, 0.97, 1)),
    scene.Item("chocolate_pudding", "box", (0.032, 0.024, 0.02), (0.5, 0.3, 0.62, 1)),
    scene.Item("orange_juice", "box", (0.032, 0.032, 0.07), (1.0, 0.72, 0.0, 1)),
)
_PHRASES = ("alphabet soup", "cream cheese", "salad dressing", "bbq sauce", "ketchup", "tomato sauce", "butter",
            "milk", "chocolate pudding", "orange juice")

ITEMS_ON_TABLE = 6
SLOTS = np.array([[x, y] for y in (-0.26, -0.08) for x in (-0.17, 0.0, 0.17)], np.float32)  # (6, 2)
PARKED = np.array([[3.0 + 0.3 * k, 3.0] for k in range(len(ITEMS))], np.float32)
BASKET_HOME = np.array([0.0, 0.2], np.float32)
SLOT_JITTER, BASKET_JITTER, MAX_YAW = 0.015, 0.02, 0.4
PLACE_CLEARANCE = 0.015

# Items other than the task's, in a fixed order per task: (T, 9).
_OTHERS = np.array([[j for j in range(len(ITEMS)) if j != i] for i in range(len(ITEMS))], np.int32)


def _grasp(item: scene.Item) -> FreeObject:
    """Fingers close across the narrower horizontal axis, pads near the top but clear of the table."""
    half_height = item.half[2]
    grasp_height = max(half_height - 0.02, -half_height + 0.028)
    grasp_axis = 0 if item.shape == "cylinder" or item.half[0] <= item.half[1] else 1
    return FreeObject(item.name, item.xml(), GRASP_CENTRE, grasp_height=grasp_height, bottom=half_height,
                      grasp_axis=grasp_axis)


def sample_layout(rng: jax.Array, task_id: jax.Array) -> Layout:
    """The task's item and five others in shuffled, jittered slots; the rest parked."""
    pick_key, slot_key, jitter_key, yaw_key, basket_key = jax.random.split(rng, 5)
    others = jax.random.permutation(pick_key, jnp.asarray(_OTHERS)[task_id])
    order = jnp.concatenate([task_id[None], others])  # item ids; the first ITEMS_ON_TABLE go on the table
    slots = jax.random.permutation(slot_key, jnp.asarray(SLOTS))
    jitter = jax.random.uniform(jitter_key, slots.shape, minval=-SLOT_JITTER, maxval=SLOT_JITTER)
    xy = jnp.asarray(PARKED)[order].at[:ITEMS_ON_TABLE].set(slots + jitter)
    half_height = jnp.asarray([item.half[2] for item in ITEMS])[order]
    placed = jnp.concatenate([xy, half_height[:, None] + 0.001], axis=1)
    position = jnp.zeros((len(ITEMS), 3)).at[order].set(placed)
    yaw = jax.random.uniform(yaw_key, (len(ITEMS),), minval=-MAX_YAW, maxval=MAX_YAW)
    basket_xy = BASKET_HOME + jax.random.uniform(basket_key, (2,), minval=-BASKET_JITTER, maxval=BASKET_JITTER)
    return Layout(position, yaw, jnp.concatenate([basket_xy, jnp.zeros(1)])[None])


_REGION_HALF_HEIGHT = 0.07
SUITE = SuiteSpec(
    name="object",
    max_steps=280,
    static_xml=scene.table(),
    fixtures=(Fixture("basket", scene.basket("basket"), regions=(Region(
        "basket", "basket", (0.0, 0.0, _REGION_HALF_HEIGHT),
        (scene.BASKET_INNER_HALF, scene.BASKET_INNER_HALF, _REGION_HALF_HEIGHT)),)),),
    objects=tuple(_grasp(item) for item in ITEMS),
    tasks=tuple(
        Task(f"pick up the {phrase} and place it in the basket",
             (Goal(IN, item.name, "basket", place_height=scene.BASKET_FLOOR_THICKNESS + PLACE_CLEARANCE),))
        for phrase, item in zip(_PHRASES, ITEMS)),
    sample_layout=sample_layout,
)
