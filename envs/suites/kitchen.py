"""Articulated kitchen fixtures shared by the Goal and Long suites, built from boxes and cylinders.

Each builder returns a `Fixture` (a mocap body placed per episode) whose moving parts are child bodies on slide or
hinge joints, with the `Articulation` data the predicates and the expert need, and its named regions. Frames:
every fixture's body frame is world-aligned, origin on the table (z = 0), front (+x) facing the agent camera.

* ``cabinet``: three drawers (bottom / middle / top) on slide joints, each with a bar handle on standoffs that
  the closed fingers hook behind (to pull it open) or push (to close it); the top of the cabinet is a region.
* ``stove``: a flat stove whose knob (hinge about z) has a lever the closed fingers push round to turn it on/off.
* ``microwave``: an open-fronted box with a door on a vertical hinge at its front-left edge, and a handle.
* ``wine_rack``: a block with a shallow tray on top.

Moving parts are *not* children of the fixture's mocap body: MJX poses the children of a mocap body from the
model (as if the mocap body stood at its model position), not from ``mocap_pos``. So each moving part is a world
body with two *placement* slide joints (x, y) ahead of its own joint; the env sets them to the fixture's position
at reset, and their huge armature and damping keep them there (a 10 N push moves one by micrometres).

Why hollow, panelled boxes: free bodies stand inside the drawers and the microwave, so the shells must not
overlap the volume the parts move through. Moving parts are class ``static`` (they collide with the gripper and
objects, not with the fixture's own panels, so only their joint ranges limit them).
"""

from __future__ import annotations

import numpy as np

from envs import scene
from envs.suites.base import Articulation, Contact, Fixture, Region, placement_joints

_WOOD, _DARK_WOOD = (0.55, 0.36, 0.2, 1), (0.42, 0.26, 0.14, 1)
_METAL = (0.6, 0.6, 0.63, 1)

# ---------------------------------------------------------------------------------------------- cabinet
CABINET_HALF_X, CABINET_HALF_Y = 0.12, 0.15
DRAWERS = ("bottom", "middle", "top")
DRAWER_SLOT_FLOOR = (0.01, 0.087, 0.164)  # z of each slot's floor (the panel under the drawer)
DRAWER_SLOT_HEIGHT = 0.067
CABINET_TOP = 0.241
DRAWER_TRAVEL = 0.23
DRAWER_FLOOR_TOP = 0.01  # above the slot floor
HANDLE_STANDOFF = 0.065  # handle bar centre in front of the drawer front
HANDLE_HEIGHT = 0.035  # above the slot floor
HANDLE_HALF_THICKNESS = 0.005
FINGER_TIP_HALF, PALM_HALF, CONTACT_MARGIN = 0.01, 0.02, 0.006  # gripper extents along a push (envs.robot)


def _panel(name, pos, half, rgba=_WOOD) -> str:
    return scene.box(name, pos, half, rgba, "static")


PLACEMENT_ARMATURE, PLACEMENT_DAMPING = 1e7, 1e6


def _moving_part(name: str, pos, joint_xml: str, geoms_xml: str) -> str:
    """A world body at ``pos`` relative to its fixture's origin, on placement slides, then on ``joint_xml``."""
    placement = "".join(
        f'<joint name="{joint}" type="slide" axis="{axis}" armature="{PLACEMENT_ARMATURE:g}" '
        f'damping="{PLACEMENT_DAMPING:g}"/>' for joint, axis in zip(placement_joints(name), ("1 0 0", "0 1 0")))
    return f'<body name="{name}" pos="{" ".join(f"{v:.5g}" for v in pos)}">{placement}{joint_xml}{geoms_xml}</body>'


def _drawer(level: int) -> tuple[str, Articulation, Region]:
    name = f"drawer_{DRAWERS[level]}"
    z0 = DRAWER_SLOT_FLOOR[level]
    hx, hy = CABINET_HALF_X, CABINET_HALF_Y
    inner_half_x, inner_half_y, wall = 0.108, hy - 0.025, 0.004
    centre_x = hx - 0.012 - inner_half_x
    handle_x = hx + HANDLE_STANDOFF
    bar_half_y = 0.095
    geoms = [
        _panel(f"{name}_front", (hx - 0.006, 0, z0 + 0.0335), (0.006, hy - 0.012, 0.032)),
        _panel(f"{name}_floor", (centre_x, 0, z0 + DRAWER_FLOOR_TOP - wall), (inner_half_x, inner_half_y, wall),
               _DARK_WOOD),
        _panel(f"{name}_left", (centre_x, inner_half_y, z0 + 0.025), (inner_half_x, wall, 0.015), _DARK_WOOD),
        _panel(f"{name}_right", (centre_x, -inner_half_y, z0 + 0.025), (inner_half_x, wall, 0.015), _DARK_WOOD),
        _panel(f"{name}_back", (centre_x - inner_half_x, 0, z0 + 0.025), (wall, inner_half_y, 0.015), _DARK_WOOD),
        _panel(f"{name}_handle", (handle_x, 0, z0 + HANDLE_HEIGHT), (HANDLE_HALF_THICKNESS, bar_half_y, 0.006),
               _METAL),
        *(_panel(f"{name}_standoff{i}", (hx + HANDLE_STANDOFF / 2, side * (bar_half_y - 0.005), z0 + HANDLE_HEIGHT),
                 (HANDLE_STANDOFF / 2, 0.005, 0.006), _METAL) for i, side in enumerate((1, -1))),
    ]
    xml = _moving_part(name, (0, 0, 0), f'<joint name="{name}_joint" type="slide" axis="1 0 0" '
                       f'range="0 {DRAWER_TRAVEL}" damping="20" armature="0.05" solreflimit="0.02 2"/>', "".join(geoms))
    handle_z = z0 + HANDLE_HEIGHT
    # Open: the closed fingertips hook behind the bar (palm clear of the drawer front and of the bar above);
    # close: they push the bar's front face.
    behind = handle_x - HANDLE_HALF_THICKNESS - PALM_HALF - CONTACT_MARGIN
    in_front = handle_x + HANDLE_HALF_THICKNESS + PALM_HALF + CONTACT_MARGIN
    articulation = Articulation(f"{name}_joint", name, 0.0, DRAWER_TRAVEL,
                                opening=Contact((behind, 0.0, handle_z), (1.0, 0.0, 0.0)),
                                closing=Contact((in_front, 0.0, handle_z), (-1.0, 0.0, 0.0), back_off=0.05))
    # The drawer's inside, floor to rim (drawer frame).
    region = Region(name, name, (centre_x, 0.0, z0 + DRAWER_FLOOR_TOP + 0.03), (inner_half_x, inner_half_y, 0.04))
    return xml, articulation, region


# Where things are put in an open drawer (drawer frame, from the region centre): towards the front of its inside,
# so a bowl clears the handle of the drawer above, which sticks out over the back of the open part.
DRAWER_PLACE_OFFSET = (0.038, 0.0)


def drawer_place_height(level: int) -> float:
    """Height above the cabinet's origin of drawer ``level``'s inner floor."""
    return DRAWER_SLOT_FLOOR[level] + DRAWER_FLOOR_TOP


def cabinet(name: str = "cabinet") -> Fixture:
    hx, hy = CABINET_HALF_X, CABINET_HALF_Y
    shell_half_z = CABINET_TOP / 2
    panels = [
        _panel(f"{name}_bottom", (0, 0, 0.005), (hx, hy, 0.005)),
        _panel(f"{name}_top", (0, 0, CABINET_TOP - 0.005), (hx, hy, 0.005)),
        _panel(f"{name}_side0", (0, hy - 0.005, shell_half_z), (hx, 0.005, shell_half_z)),
        _panel(f"{name}_side1", (0, -hy + 0.005, shell_half_z), (hx, 0.005, shell_half_z)),
        _panel(f"{name}_back", (-hx + 0.005, 0, shell_half_z), (0.005, hy - 0.01, shell_half_z)),
        *(_panel(f"{name}_divider{k}", (0, 0, DRAWER_SLOT_FLOOR[k] + DRAWER_SLOT_HEIGHT + 0.005),
                 (hx, hy - 0.01, 0.005)) for k in range(2)),
    ]
    drawers = [_drawer(level) for level in range(len(DRAWERS))]
    top = Region(f"{name}_top", name, (0.0, 0.0, CABINET_TOP + 0.11), (hx - 0.01, hy - 0.01, 0.12))
    return Fixture(name, scene.fixture_body(name, "".join(panels)) + "".join(d[0] for d in drawers),
                   regions=(top, *(d[2] for d in drawers)), articulations=tuple(d[1] for d in drawers))


# ---------------------------------------------------------------------------------------------- stove
STOVE_HALF = (0.11, 0.1, 0.012)
STOVE_TOP = 2 * STOVE_HALF[2]
KNOB_POSITION = (0.085, 0.065)  # stove frame, on the top surface
KNOB_RANGE = 1.6  # rad
LEVER_REACH, LEVER_HALF_WIDTH, LEVER_HALF_HEIGHT = 0.05, 0.005, 0.012
COOK_CENTRE = (-0.02, -0.01)


def stove(name: str = "stove") -> Fixture:
    """A flat stove; its knob turns on about +z (the lever, pointing at the agent when off, swings to +y)."""
    hz = STOVE_HALF[2]
    burners = "".join(
        f'<geom class="visual" type="cylinder" pos="{COOK_CENTRE[0]:.3f} {COOK_CENTRE[1] + dy:.3f} {STOVE_TOP + 0.001}" '
        f'size="0.04 0.001" rgba="0.55 0.12 0.08 1"/>' for dy in (-0.045, 0.045))
    lever_z = LEVER_HALF_HEIGHT + 0.004
    knob = _moving_part(
        f"{name}_knob", (*KNOB_POSITION, STOVE_TOP),
        f'<joint name="{name}_knob_joint" type="hinge" axis="0 0 1" range="0 {KNOB_RANGE}" damping="0.05" '
        'armature="0.002"/>',
        '<geom class="visual" type="cylinder" pos="0 0 0.012" size="0.016 0.012" rgba="0.12 0.12 0.12 1"/>'
        + scene.box(f"{name}_knob_lever", (LEVER_REACH / 2, 0, lever_z),
                    (LEVER_REACH / 2, LEVER_HALF_WIDTH, LEVER_HALF_HEIGHT), (0.85, 0.85, 0.85, 1), "static",
                    mass=0.02))
    xml = scene.fixture_body(name, scene.box(f"{name}_geom", (0, 0, hz), STOVE_HALF, (0.22, 0.22, 0.24, 1), "static")
                             + burners) + knob
    # The closed fingertips (bottom just above the stove top) push the lever's side near its tip.
    push_x = LEVER_REACH * 0.8
    side = LEVER_HALF_WIDTH + PALM_HALF + CONTACT_MARGIN
    tcp_z = 0.029  # knob frame: fingertips 4 mm above the stove top
    knob_joint = Articulation(f"{name}_knob_joint", f"{name}_knob", 0.0, KNOB_RANGE,
                              opening=Contact((push_x, -side, tcp_z), (0.0, 1.0, 0.0)),
                              closing=Contact((push_x, side, tcp_z), (0.0, -1.0, 0.0)))
    cook = Region(f"{name}_cook", name, (*COOK_CENTRE, STOVE_TOP + 0.04), (0.085, 0.085, 0.05))
    front = Region(f"{name}_front", name, (0.22, -0.01, 0.01), (0.045, 0.045, 0.03))
    return Fixture(name, xml, regions=(cook, front), articulations=(knob_joint,))


# ---------------------------------------------------------------------------------------------- microwave
MICROWAVE_HALF = (0.11, 0.15, 0.13)
MICROWAVE_FLOOR = 0.02
DOOR_RANGE = 1.7
DOOR_HALF_THICKNESS = 0.01


def microwave(name: str = "microwave") -> Fixture:
    """Door hinge at the front −y edge, axis −z, so a positive angle swings the door out to +x (open)."""
    hx, hy, hz = MICROWAVE_HALF
    white, black = (0.85, 0.85, 0.87, 1), (0.1, 0.1, 0.12, 1)
    shell = [
        _panel(f"{name}_floor", (0, 0, MICROWAVE_FLOOR / 2), (hx, hy, MICROWAVE_FLOOR / 2), white),
        _panel(f"{name}_roof", (0, 0, 2 * hz - 0.01), (hx, hy, 0.01), white),
        _panel(f"{name}_side0", (0, hy - 0.005, hz), (hx, 0.005, hz), white),
        _panel(f"{name}_side1", (0, -hy + 0.005, hz), (hx, 0.005, hz), white),
        _panel(f"{name}_back", (-hx + 0.005, 0, hz), (0.005, hy - 0.01, hz), white),
    ]
    t = DOOR_HALF_THICKNESS
    door_width = 2 * hy
    handle_y, handle_x = door_width - 0.02, 2 * t + 0.05
    door = _moving_part(
        f"{name}_door", (hx, -hy, 0),
        f'<joint name="{name}_door_joint" type="hinge" axis="0 0 -1" range="0 {DOOR_RANGE}" damping="0.3" '
        'armature="0.01"/>',
        scene.box(f"{name}_door_panel", (t, hy, hz), (t, hy, hz - 0.01), black, "static", mass=0.3)
            + scene.box(f"{name}_handle", (handle_x, handle_y, 0.21), (0.005, 0.008, 0.04), _METAL, "static",
                        mass=0.02)
            + "".join(scene.box(f"{name}_handle_standoff{i}", ((2 * t + handle_x) / 2, handle_y, z),
                                ((handle_x - 2 * t) / 2, 0.006, 0.005), _METAL, "static", mass=0.01)
                      for i, z in enumerate((0.18, 0.24))))
    # Close: push the door's outer face (+x in the door frame) at mid height, a third of its width from the
    # free edge (clear of the handle). Open: hook the handle near the top, palm above the door.
    closing = Contact((2 * t + PALM_HALF + CONTACT_MARGIN, 0.19, hz), (-1.0, 0.0, 0.0))
    opening = Contact(((2 * t + handle_x) / 2, handle_y, 0.235), (1.0, 0.0, 0.0))
    door_joint = Articulation(f"{name}_door_joint", f"{name}_door", 0.0, DOOR_RANGE, opening=opening,
                              closing=closing)
    inside = Region(name, name, (-0.01, 0.0, MICROWAVE_FLOOR + 0.05), (hx - 0.02, hy - 0.02, 0.06))
    return Fixture(name, scene.fixture_body(name, "".join(shell)) + door, regions=(inside,),
                   articulations=(door_joint,))


# ---------------------------------------------------------------------------------------------- wine rack
RACK_HALF = (0.07, 0.07, 0.04)
RACK_TOP = 2 * RACK_HALF[2]


def wine_rack(name: str = "wine_rack") -> Fixture:
    hx, hy, hz = RACK_HALF
    wall = 0.006
    walls = "".join(
        _panel(f"{name}_rail{i}", (sx * (hx - wall), sy * (hy - wall), RACK_TOP + 0.012),
               (wall if sx else hx, wall if sy else hy, 0.012), _DARK_WOOD)
        for i, (sx, sy) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))))
    xml = scene.fixture_body(name, _panel(f"{name}_block", (0, 0, hz), RACK_HALF) + walls)
    return Fixture(name, xml, regions=(Region(name, name, (0, 0, RACK_TOP + 0.15), (hx - wall, hy - wall, 0.15)),))


def parked(count: int, row: float) -> np.ndarray:
    """(count, 2) far-away xy positions (out of every camera's view) for bodies a task does not use."""
    return np.array([[3.0 + 0.6 * k, row] for k in range(count)], np.float32)
