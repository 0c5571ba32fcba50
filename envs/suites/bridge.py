"""Bridge (SimplerEnv-WidowX): the four tasks of SimplerEnv's WidowX evaluation, on a WidowX-like arm (`envs.widowx`).

Tasks (SimplerEnv's instructions): put the spoon on the towel, put the carrot on the plate, stack the green block on
the yellow block (3 cm cubes), put the eggplant into the yellow basket (a sink scene). All four share one model;
what a task does not use is parked off the table. The datasets (`TRAINING_SUITE`) add three distractor tasks that
are trained on and never evaluated (the carrot to the towel, the spoon to the plate, the eggplant to the towel), in
a long-tailed mix (`DEMO_SHARES`).

Evaluation episodes (`evaluation_layout`): SimplerEnv's grids, 24 per task.
* spoon → towel, carrot → plate: the four corners of a square of side 15 cm (±7.5 cm around the workspace centre);
  the 12 ordered (source corner, target corner) pairs × 2 source yaws (0, π/2).
* green → yellow cube: the 12 ordered corner pairs of a square of side 5 cm and of one of side 10 cm.
* eggplant → basket: 8 positions on the counter beside the sink (2 × 4 grid) × 3 yaws; the basket is fixed in the sink.
Fresh layouts (`sample_layout`, any seed but the evaluation one) draw from the same ranges: two distinct corners
jittered ±2 cm with a uniform yaw; a cube square side uniform in [5, 10] cm; the eggplant anywhere on its grid's
rectangle with a yaw in its grid's yaw range.

Object shapes are primitives (collision boxes, visual cylinders/spheres); their sizes are what the success rule
(`envs.bridge_env`) reads as the bounding-box half extents (``SOURCE_HALF``, ``TARGET_HALF``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import scene, widowx
from envs.suites.base import GRASP_CENTRE, IN, ON, Fixture, FreeObject, Goal, Layout, Region, SuiteSpec, Task

MAX_STEPS = 120  # SimplerEnv-WidowX's time limit (control steps at 5 Hz)
EPISODES_PER_TASK = 24
WORKSPACE_CENTRE = (-0.12, 0.0)  # 0.30 m in front of the arm's base (envs.widowx.BASE_POSITION)
CORNER_HALF = 0.075  # spoon/carrot grid: ±7.5 cm
CUBE_GRID_SIDES = (0.05, 0.10)
CUBE_HALF = 0.015
PARK_X = 2.0  # parked things stand on the floor plane this far in front, out of the camera's view

SPOON_HALF = (0.065, 0.011, 0.012)
CARROT_HALF = (0.055, 0.016, 0.016)
EGGPLANT_HALF = (0.05, 0.024, 0.024)
TOWEL_HALF = (0.07, 0.07, 0.003)
PLATE_RADIUS, PLATE_HALF_HEIGHT = 0.07, 0.006
SINK_INNER_HALF, SINK_WALL_HEIGHT, SINK_WALL = 0.11, 0.04, 0.01
BASKET_INNER_HALF, BASKET_WALL_HEIGHT = 0.075, 0.05
SINK_CENTRE = (-0.13, 0.11)
# The eggplant's grid on the counter beside the sink: 2 rows (x) × 4 columns (y), and 3 yaws.
EGGPLANT_X = (-0.17, -0.09)
EGGPLANT_Y = (-0.085, -0.115, -0.145, -0.175)
EGGPLANT_YAW = (np.pi / 2 - np.pi / 6, np.pi / 2, np.pi / 2 + np.pi / 6)
CLEARANCE = 0.004  # released objects' bottom above the target's top
# The third-person camera: in front of the arm and to its right, looking down at the workspace (as Bridge's
# over-the-table view does), closer than the LIBERO suites' agent view.
CAMERA_POSITION, CAMERA_TARGET = np.array([0.28, -0.42, 0.5]), np.array([-0.14, 0.02, 0.03])


def _camera() -> str:
    forward = (CAMERA_TARGET - CAMERA_POSITION) / np.linalg.norm(CAMERA_TARGET - CAMERA_POSITION)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(-forward, right)
    def numbers(values) -> str:
        return " ".join(f"{float(v):.5g}" for v in values)

    return f'<camera name="third_person" pos="{numbers(CAMERA_POSITION)}" xyaxes="{numbers([*right, *up])}" fovy="50"/>'

_ORANGE, _GREEN, _YELLOW, _PURPLE = (0.95, 0.45, 0.08, 1), (0.15, 0.65, 0.2, 1), (0.95, 0.85, 0.15, 1), (0.4, 0.15, 0.45, 1)


GRASP_TABLE_CLEARANCE = 0.003  # the finger pads' lowest point above the table at a grasp


def _object(name: str, half, rgba, cls: str = "object", visual: str = "", axis: int = 1, mass: float = 0.06):
    """A free body: a collision box (class ``cls``) of half extents ``half``, and visual decoration. The expert
    grasps it across local axis ``axis`` at its centre, or higher where the finger pads would reach the table."""
    return FreeObject(
        name, f'<body name="{name}"><freejoint name="{name}_joint"/>'
              + scene.box(f"{name}_geom", (0, 0, 0), half, (0, 0, 0, 0) if visual else rgba,
                          f"{cls}_hidden" if visual else cls, mass)
              + visual + '</body>',
        GRASP_CENTRE, grasp_height=max(0.0, widowx.PAD_REACH + GRASP_TABLE_CLEARANCE - half[2]), bottom=half[2],
        grasp_axis=axis)


def _spoon() -> FreeObject:
    """A spoon lying on its back: the bowl flat on the table at +x, the handle rising from it to -x. Its collision
    box is that bounding box (2.4 cm tall): the finger pads, which reach 1.7 cm below the TCP and stop 3 mm above
    the table, then overlap it by 2 cm (a 1.4 cm-tall box would leave them 1 cm, too little to keep a carried
    spoon from tilting out of the grasp)."""
    hx, _, hz = SPOON_HALF
    steel = "0.75 0.75 0.78 1"
    bowl_x, bowl_z = hx - 0.02, -hz + 0.004
    visual = (f'<geom class="visual" type="capsule" fromto="{bowl_x - 0.015:.4f} 0 {bowl_z:.4f} {-hx + 0.004:.4f} 0 '
              f'{hz - 0.004:.4f}" size="0.004" rgba="{steel}"/>'
              f'<geom class="visual" type="cylinder" pos="{bowl_x:.4f} 0 {bowl_z:.4f}" size="0.02 0.004" '
              f'rgba="{steel}"/>')
    return _object("spoon", SPOON_HALF, (0.75, 0.75, 0.78, 1), visual=visual)


def _carrot() -> FreeObject:
    hx, hy, _ = CARROT_HALF
    colour = " ".join(map(str, _ORANGE))
    visual = (f'<geom class="visual" type="cylinder" fromto="{-hx} 0 0 {hx} 0 0" size="{hy}" rgba="{colour}"/>'
              f'<geom class="visual" type="cylinder" fromto="{-hx - 0.02} 0 0 {-hx} 0 0" size="0.006" '
              'rgba="0.2 0.6 0.15 1"/>')
    return _object("carrot", CARROT_HALF, _ORANGE, visual=visual)


def _eggplant() -> FreeObject:
    hx, hy, _ = EGGPLANT_HALF
    colour = " ".join(map(str, _PURPLE))
    visual = (f'<geom class="visual" type="cylinder" fromto="{-hx + hy} 0 0 {hx - hy} 0 0" size="{hy}" '
              f'rgba="{colour}"/>'
              f'<geom class="visual" type="sphere" pos="{hx - hy} 0 0" size="{hy}" rgba="{colour}"/>'
              f'<geom class="visual" type="sphere" pos="{-hx + hy} 0 0" size="{hy}" rgba="{colour}"/>'
              f'<geom class="visual" type="cylinder" fromto="{hx - 0.005} 0 0 {hx + 0.012} 0 0" size="0.008" '
              'rgba="0.25 0.5 0.2 1"/>')
    return _object("eggplant", EGGPLANT_HALF, _PURPLE, visual=visual, mass=0.08)


def _towel() -> str:
    return scene.fixture_body("towel", scene.box("towel_geom", (0, 0, TOWEL_HALF[2]), TOWEL_HALF,
                                                 (0.35, 0.5, 0.8, 1), "static"))


def _plate() -> str:
    return scene.fixture_body("plate", scene.round_solid("plate_geom", (0, 0, PLATE_HALF_HEIGHT), PLATE_RADIUS,
                                                         PLATE_HALF_HEIGHT, (0.93, 0.93, 0.9, 1), "static"))


def _sink() -> str:
    """A steel basin rim around a square of half side ``SINK_INNER_HALF`` (its floor is the table plane) with the
    yellow basket at its centre."""
    steel = (0.62, 0.64, 0.66, 1)
    inner, wall, height = SINK_INNER_HALF, SINK_WALL, SINK_WALL_HEIGHT
    walls = "".join(
        scene.box(f"sink_wall{i}", (sx * (inner + wall), sy * (inner + wall), height / 2),
                  (wall if sx else inner + 2 * wall, wall if sy else inner + 2 * wall, height / 2), steel, "static")
        for i, (sx, sy) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))))
    floor = (f'<geom class="visual" type="box" pos="0 0 0.0005" size="{inner} {inner} 0.0005" '
             f'rgba="{" ".join(map(str, steel))}"/>')
    return scene.fixture_body("sink", walls + floor)


def _basket() -> str:
    """The yellow basket: `scene.basket`'s shape, recoloured."""
    return scene.basket("basket", BASKET_INNER_HALF, BASKET_WALL_HEIGHT).replace(
        'rgba="0.62 0.45 0.22 1"', 'rgba="0.9 0.78 0.2 1"').replace('rgba="0.55 0.4 0.2 1"', 'rgba="0.85 0.72 0.18 1"')


BASKET_REGION = Region("basket_inside", "basket", (0.0, 0.0, BASKET_WALL_HEIGHT / 2),
                       (BASKET_INNER_HALF, BASKET_INNER_HALF, BASKET_WALL_HEIGHT / 2))
FIXTURES = (Fixture("towel", _towel()), Fixture("plate", _plate()), Fixture("sink", _sink()),
            Fixture("basket", _basket(), regions=(BASKET_REGION,)))
OBJECTS = (_spoon(), _carrot(),
           _object("green_cube", (CUBE_HALF,) * 3, _GREEN, axis=0, mass=0.03),
           _object("yellow_cube", (CUBE_HALF,) * 3, _YELLOW, cls="support", axis=0, mass=0.03),
           _eggplant())
SPOON, CARROT, GREEN_CUBE, YELLOW_CUBE, EGGPLANT = range(len(OBJECTS))
TOWEL, PLATE, SINK, BASKET = range(len(FIXTURES))

# Task -> source object, and the fixture it goes to (-1: the yellow cube, or the basket in the sink).
# Tasks 0-3 are SimplerEnv's evaluation tasks; 4-6 are distractor tasks (`TRAINING_SUITE`).
TASK_SOURCE = np.array([SPOON, CARROT, GREEN_CUBE, EGGPLANT, CARROT, SPOON, EGGPLANT], np.int32)
TASK_TARGET_FIXTURE = np.array([TOWEL, PLATE, -1, -1, TOWEL, PLATE, TOWEL], np.int32)
TASKS = (
    Task("put the spoon on the towel",
         (Goal(ON, "spoon", "towel", place_height=2 * TOWEL_HALF[2] + CLEARANCE),)),
    Task("put carrot on plate",
         (Goal(ON, "carrot", "plate", place_height=2 * PLATE_HALF_HEIGHT + CLEARANCE),)),
    Task("stack the green block on the yellow block",
         (Goal(ON, "green_cube", "yellow_cube", place_height=CUBE_HALF + CLEARANCE),)),
    Task("put eggplant into yellow basket",
         (Goal(IN, "eggplant", "basket_inside", place_height=scene.BASKET_FLOOR_THICKNESS + 0.01),)),
)
# Trained on, never evaluated (as the paper's Bridge training data holds many tasks besides the four evaluated):
# the evaluation tasks' objects moved to the other targets, on the spoon/carrot corner grid.
DISTRACTOR_TASKS = (
    Task("put the carrot on the towel",
         (Goal(ON, "carrot", "towel", place_height=2 * TOWEL_HALF[2] + CLEARANCE),)),
    Task("put the spoon on the plate",
         (Goal(ON, "spoon", "plate", place_height=2 * PLATE_HALF_HEIGHT + CLEARANCE),)),
    Task("put the eggplant on the towel",
         (Goal(ON, "eggplant", "towel", place_height=2 * TOWEL_HALF[2] + CLEARANCE),)),
)
# The long-tailed task mix of the training datasets (`TRAINING_SUITE.demo_shares`): each task's demonstrations
# as a share of the most frequent task's (``--demos-per-task``). Bridge's tasks are long-tailed; these shares are
# this suite's choice, not Bridge's counts: the head is a distractor task, and the evaluated tasks sit from
# 60% down to the tail (Stack Cube, 25%), where the paper's argument for MEE (reliability on rare data) bites.
DEMO_SHARES = (0.5, 0.6, 0.25, 0.35, 1.0, 0.8, 0.3)

# SimplerEnv's success rule reads bounding boxes: each task's source half extents, and its target's half extents
# and bounding-box centre height above the target body's origin.
_PLATE_BOX = (PLATE_RADIUS, PLATE_RADIUS, PLATE_HALF_HEIGHT)
_BASKET_BOX = (BASKET_INNER_HALF, BASKET_INNER_HALF, BASKET_WALL_HEIGHT / 2)
SOURCE_HALF = np.array([SPOON_HALF, CARROT_HALF, (CUBE_HALF,) * 3, EGGPLANT_HALF, CARROT_HALF, SPOON_HALF,
                        EGGPLANT_HALF], np.float32)
TARGET_HALF = np.array([TOWEL_HALF, _PLATE_BOX, (CUBE_HALF,) * 3, _BASKET_BOX, TOWEL_HALF, _PLATE_BOX, TOWEL_HALF],
                       np.float32)
TARGET_CENTRE_HEIGHT = np.array([TOWEL_HALF[2], PLATE_HALF_HEIGHT, 0.0, BASKET_WALL_HEIGHT / 2, TOWEL_HALF[2],
                                 PLATE_HALF_HEIGHT, TOWEL_HALF[2]], np.float32)

_CORNERS = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float32)
_PAIRS = np.array([(i, j) for i in range(4) for j in range(4) if i != j], np.int32)  # 12 ordered pairs


def _parked() -> tuple[np.ndarray, np.ndarray]:
    """Every object's and fixture's parked position (on the floor plane, spread along y, off camera)."""
    objects = np.array([[PARK_X, 0.4 * k - 0.8, o_bottom] for k, o_bottom in
                        enumerate(o.bottom for o in OBJECTS)], np.float32)
    fixtures = np.array([[PARK_X + 1.0, 0.8 * k - 1.2, 0.0] for k in range(len(FIXTURES))], np.float32)
    return objects, fixtures


PARKED_OBJECTS, PARKED_FIXTURES = _parked()


def _layout(task_id: jax.Array, source_xy: jax.Array, source_yaw: jax.Array, target_xy: jax.Array) -> Layout:
    """The task's layout with its source at ``source_xy`` (yaw ``source_yaw``) and its target at ``target_xy``
    (the yellow cube, the towel or the plate); everything else parked. The sink task ignores ``target_xy``."""
    objects = jnp.asarray(PARKED_OBJECTS)
    fixtures = jnp.asarray(PARKED_FIXTURES)
    source = jnp.asarray(TASK_SOURCE)[task_id]
    source_position = jnp.concatenate([source_xy, jnp.asarray(OBJECTS_BOTTOM)[source][None] + 0.001])
    objects = objects.at[source].set(source_position)
    cube_task = task_id == 2
    yellow = jnp.where(cube_task, jnp.concatenate([target_xy, jnp.array([CUBE_HALF + 0.001])]),
                       objects[YELLOW_CUBE])
    objects = objects.at[YELLOW_CUBE].set(yellow)
    target_fixture = jnp.asarray(TASK_TARGET_FIXTURE)[task_id]
    on_table = jnp.concatenate([target_xy, jnp.zeros(1)])
    fixtures = jnp.where((jnp.arange(len(FIXTURES)) == target_fixture)[:, None], on_table, fixtures)
    sink_task = task_id == 3
    sink_position = jnp.array([*SINK_CENTRE, 0.0])
    fixtures = fixtures.at[SINK].set(jnp.where(sink_task, sink_position, fixtures[SINK]))
    fixtures = fixtures.at[BASKET].set(jnp.where(sink_task, sink_position, fixtures[BASKET]))
    # The fingers close along the green cube's local x. A cube is the same under quarter turns, so the layout turns
    # it whenever the move is at least as long along x as along y (diagonals included): the fingers then stay off
    # a yellow cube beside it along x (5 cm apart on the small grid), and on the 10 cm square's diagonals the cube
    # carried unturned slipped out of the grasp in the last centimetres of the place descent (docs/bridge.md).
    offset = jnp.abs(target_xy - source_xy)
    source_yaw = jnp.where(cube_task & (offset[0] > offset[1] - 1e-3), source_yaw + np.pi / 2, source_yaw)
    yaw = jnp.zeros(len(OBJECTS)).at[source].set(source_yaw)
    return Layout(objects, yaw, fixtures)


OBJECTS_BOTTOM = np.array([o.bottom for o in OBJECTS], np.float32)


def evaluation_layout(task_id: jax.Array, episode: jax.Array) -> Layout:
    """Evaluation episode ``episode`` (0..23) of task ``task_id`` on SimplerEnv's grids (module docstring)."""
    centre = jnp.asarray(WORKSPACE_CENTRE)
    pair = jnp.asarray(_PAIRS)[episode % 12]
    corners = jnp.asarray(_CORNERS)
    # spoon, carrot: pair × 2 yaws; cubes: pair × 2 grid sides.
    half = jnp.where(task_id == 2, jnp.asarray(CUBE_GRID_SIDES)[episode // 12] / 2, CORNER_HALF)
    source_xy = centre + half * corners[pair[0]]
    target_xy = centre + half * corners[pair[1]]
    source_yaw = jnp.where(task_id == 2, 0.0, (episode // 12) * (np.pi / 2))
    eggplant_xy = jnp.array([jnp.asarray(EGGPLANT_X)[(episode // 3) % 2], jnp.asarray(EGGPLANT_Y)[episode // 6]])
    eggplant_yaw = jnp.asarray(EGGPLANT_YAW)[episode % 3]
    sink_task = task_id == 3
    return _layout(task_id, jnp.where(sink_task, eggplant_xy, source_xy), jnp.where(sink_task, eggplant_yaw, source_yaw),
                   target_xy)


CORNER_JITTER = 0.02


def sample_layout(rng: jax.Array, task_id: jax.Array) -> Layout:
    """A fresh layout from the evaluation grids' ranges (module docstring)."""
    pair_key, jitter_key, yaw_key, side_key, egg_key = jax.random.split(rng, 5)
    centre = jnp.asarray(WORKSPACE_CENTRE)
    pair = jnp.asarray(_PAIRS)[jax.random.randint(pair_key, (), 0, 12)]
    corners = jnp.asarray(_CORNERS)
    cube_half = jax.random.uniform(side_key, (), minval=CUBE_GRID_SIDES[0], maxval=CUBE_GRID_SIDES[1]) / 2
    cube_task = task_id == 2
    half = jnp.where(cube_task, cube_half, CORNER_HALF)
    jitter = jnp.where(cube_task, 0.0, 1.0) * jax.random.uniform(jitter_key, (2, 2), minval=-CORNER_JITTER,
                                                                  maxval=CORNER_JITTER)
    source_xy = centre + half * corners[pair[0]] + jitter[0]
    target_xy = centre + half * corners[pair[1]] + jitter[1]
    source_yaw = jnp.where(cube_task, 0.0, jax.random.uniform(yaw_key, (), maxval=np.pi))
    unit = jax.random.uniform(egg_key, (3,))
    eggplant_xy = jnp.array([EGGPLANT_X[0] + unit[0] * (EGGPLANT_X[1] - EGGPLANT_X[0]),
                             EGGPLANT_Y[0] + unit[1] * (EGGPLANT_Y[-1] - EGGPLANT_Y[0])])
    eggplant_yaw = EGGPLANT_YAW[0] + unit[2] * (EGGPLANT_YAW[-1] - EGGPLANT_YAW[0])
    sink_task = task_id == 3
    return _layout(task_id, jnp.where(sink_task, eggplant_xy, source_xy), jnp.where(sink_task, eggplant_yaw, source_yaw),
                   target_xy)


SUITE = SuiteSpec(
    name="bridge",
    max_steps=MAX_STEPS,
    static_xml=scene.table() + _camera(),
    fixtures=FIXTURES,
    objects=OBJECTS,
    tasks=TASKS,
    sample_layout=sample_layout,
)
# What the suite's datasets hold: the four evaluation tasks (the same task ids) and the distractor tasks, in the
# long-tailed mix `DEMO_SHARES`. Evaluation (`envs.make("bridge")`) runs the four.
TRAINING_SUITE = dataclasses.replace(SUITE, tasks=TASKS + DISTRACTOR_TASKS, demo_shares=DEMO_SHARES)
