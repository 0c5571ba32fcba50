"""MJCF building blocks for tabletop scenes made only of primitives, and the model assembler.

Why primitives only, and why boxes for collision: MJX (JAX) has no box–cylinder collision function, and
box/plane contacts are the cheapest ones it has. So every *colliding* geom here is a box or the table plane;
round things (plates, cans, the ramekin, bowl bottoms) get a visible cylinder (group 1, no contacts) plus a
hidden collision box (group 3) inscribed in it. The renderer (`envs.camera`) draws groups 0–2 only.

Contact filtering (bit masks; MuJoCo collides two geoms when ``contype_a & conaffinity_b`` or vice versa):

=============  =======  ===========  ====================================================
class          contype  conaffinity  collides with
=============  =======  ===========  ====================================================
static         1        4            gripper, objects (table plane, fixtures, plates)
table          9        4            like static, plus bowl rims (bit 8)
object         2        5            static, gripper — objects do not collide with each other
rim            2        12           gripper and the table plane only (cheap: 8 rim boxes/bowl)
support        1        13           static, table, objects, gripper, other supports (things others rest on:
                                     a movable plate, a bowl's base in the Goal and Long suites)
gripper        4        0            static, objects, rims, supports
=============  =======  ===========  ====================================================

Objects not colliding with each other is a speed simplification: layouts keep them apart, and a carried object is
lifted above the others.

Length unit: metres. The table surface is the plane z = 0.
"""

from __future__ import annotations

import dataclasses
import re

import mujoco
import numpy as np

RGBA = tuple[float, float, float, float]

TABLE_HALF_EXTENT = (0.55, 0.5)
TABLE_THICKNESS = 0.04


def _fmt(values) -> str:
    return " ".join(f"{float(v):.5g}" for v in np.atleast_1d(values))


def _rgba(rgba: RGBA) -> str:
    return _fmt(rgba)


def box(name: str, pos, half, rgba: RGBA, cls: str, mass: float | None = None, quat=None) -> str:
    """A box geom (visible and colliding unless ``cls`` says otherwise)."""
    extra = f' mass="{mass:.5g}"' if mass is not None else ""
    extra += f' quat="{_fmt(quat)}"' if quat is not None else ""
    return (f'<geom name="{name}" class="{cls}" type="box" pos="{_fmt(pos)}" size="{_fmt(half)}" '
            f'rgba="{_rgba(rgba)}"{extra}/>')


def round_solid(name: str, pos, radius: float, half_height: float, rgba: RGBA, cls: str,
                mass: float | None = None) -> str:
    """A visible cylinder plus an inscribed collision box (see the module docstring for why)."""
    collision_half = (radius / np.sqrt(2.0) * 1.15, radius / np.sqrt(2.0) * 1.15, half_height)
    return (f'<geom name="{name}_visual" class="visual" type="cylinder" pos="{_fmt(pos)}" '
            f'size="{_fmt((radius, half_height))}" rgba="{_rgba(rgba)}"/>'
            + box(name, pos, collision_half, (0, 0, 0, 0), f"{cls}_hidden", mass))


# ----------------------------------------------------------------------------------------------- fixtures
def table() -> str:
    """The table: a collision plane at z = 0 (hidden), a visible wooden top and legs, a grey floor."""
    hx, hy = TABLE_HALF_EXTENT
    legs = "".join(
        f'<geom class="visual" type="box" pos="{sx * (hx - 0.05):.3f} {sy * (hy - 0.05):.3f} -0.4" '
        f'size="0.025 0.025 0.37" rgba="0.35 0.25 0.15 1"/>'
        for sx in (-1, 1) for sy in (-1, 1))
    return (
        '<geom name="table_plane" class="table" type="plane" size="0 0 1" rgba="0 0 0 0" group="3"/>'
        f'<geom name="table_top" class="visual" type="box" pos="0 0 {-TABLE_THICKNESS / 2}" '
        f'size="{hx} {hy} {TABLE_THICKNESS / 2}" rgba="0.72 0.56 0.38 1"/>'
        + legs
        + '<geom name="floor" class="visual" type="plane" pos="0 0 -0.77" size="0 0 1" rgba="0.42 0.42 0.45 1"/>'
    )


PLATE_RADIUS, PLATE_HALF_HEIGHT = 0.085, 0.008


def fixture_body(name: str, geoms_xml: str) -> str:
    """A mocap (immovable, per-episode placeable) body at the table origin; its geoms sit above z = 0."""
    return f'<body name="{name}" mocap="true">{geoms_xml}</body>'


def plate(name: str) -> str:
    """A flat white plate; its top surface is at z = 2 * PLATE_HALF_HEIGHT."""
    return fixture_body(name, round_solid(f"{name}_geom", (0, 0, PLATE_HALF_HEIGHT), PLATE_RADIUS,
                                          PLATE_HALF_HEIGHT, (0.93, 0.93, 0.9, 1), "static"))


BASKET_INNER_HALF, BASKET_WALL_HEIGHT, BASKET_FLOOR_THICKNESS = 0.1, 0.06, 0.006


def basket(name: str, inner_half: float = BASKET_INNER_HALF, wall_height: float = BASKET_WALL_HEIGHT) -> str:
    """An open-top basket: a floor slab and four low walls."""
    t = BASKET_FLOOR_THICKNESS
    colour = (0.62, 0.45, 0.22, 1)
    walls = "".join(
        box(f"{name}_wall{i}", (sx * (inner_half + t), sy * (inner_half + t), wall_height / 2),
            (t if sx else inner_half + 2 * t, t if sy else inner_half + 2 * t, wall_height / 2), colour, "static")
        for i, (sx, sy) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))))
    return fixture_body(name, box(f"{name}_floor", (0, 0, t / 2), (inner_half + 2 * t, inner_half + 2 * t, t / 2),
                  (0.55, 0.4, 0.2, 1), "static")
            + walls)


# ----------------------------------------------------------------------------------------------- objects
BOWL_RIM_RADIUS, BOWL_HEIGHT, BOWL_RIM_SEGMENTS = 0.052, 0.05, 8
BOWL_BASE_THICKNESS = 0.01


def bowl(name: str, rgba: RGBA, base_class: str = "object") -> str:
    """A free bowl: a base slab and a ring of ``BOWL_RIM_SEGMENTS`` wall boxes (grasped by the rim).

    The body origin is the centre of the bowl's bottom face. ``base_class="support"`` lets objects rest in it and
    it rest on other free bodies (a movable plate).
    """
    segments = []
    tangential_half = BOWL_RIM_RADIUS * np.tan(np.pi / BOWL_RIM_SEGMENTS) + 0.003
    wall_half_height = (BOWL_HEIGHT - BOWL_BASE_THICKNESS) / 2
    for k in range(BOWL_RIM_SEGMENTS):
        angle = 2 * np.pi * k / BOWL_RIM_SEGMENTS
        quat = (np.cos(angle / 2), 0, 0, np.sin(angle / 2))
        pos = (BOWL_RIM_RADIUS * np.cos(angle), BOWL_RIM_RADIUS * np.sin(angle),
               BOWL_BASE_THICKNESS + wall_half_height)
        segments.append(box(f"{name}_rim{k}", pos, (0.005, tangential_half, wall_half_height), rgba, "rim",
                            mass=0.01, quat=quat))
    return (f'<body name="{name}"><freejoint name="{name}_joint"/>'
            + round_solid(f"{name}_base", (0, 0, BOWL_BASE_THICKNESS / 2), BOWL_RIM_RADIUS - 0.004,
                          BOWL_BASE_THICKNESS / 2, rgba, base_class, mass=0.08)
            + "".join(segments) + '</body>')


def free_plate(name: str) -> str:
    """A plate that can be pushed (class ``support``); the body origin is the centre of its bottom face."""
    # KEEP_INERTIA: the pushed plate keeps its geom inertia (with the isotropic one, the Goal expert's push failed
    # 1 of 5 states); a flat 0.2 kg disc is not what random swipes spin up.
    return (f'<body name="{name}">{KEEP_INERTIA}<freejoint name="{name}_joint"/>'
            + round_solid(f"{name}_geom", (0, 0, PLATE_HALF_HEIGHT), PLATE_RADIUS, PLATE_HALF_HEIGHT,
                          (0.93, 0.93, 0.9, 1), "support", mass=0.2)
            + '</body>')


@dataclasses.dataclass(frozen=True)
class Item:
    """A grocery item: a box or an upright cylinder (``half`` = (radius, radius, half height) for cylinders)."""

    name: str
    shape: str  # "box" | "cylinder"
    half: tuple[float, float, float]
    rgba: RGBA
    mass: float = 0.15
    decoration: str = ""  # extra visual-only geoms (a mug's handle, a label), body frame

    def xml(self) -> str:
        """A free body whose origin is the item's centre."""
        body = f'<body name="{self.name}"><freejoint name="{self.name}_joint"/>'
        if self.shape == "cylinder":
            body += round_solid(f"{self.name}_geom", (0, 0, 0), self.half[0], self.half[2], self.rgba, "object",
                                self.mass)
        else:
            body += box(f"{self.name}_geom", (0, 0, 0), self.half, self.rgba, "object", self.mass)
        return body + self.decoration + '</body>'


# ----------------------------------------------------------------------------------------------- assembly
_DEFAULTS = """
<default>
  <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="1.0 0.01 0.001" density="500"/>
  <default class="static"><geom contype="1" conaffinity="4" group="0"/></default>
  <default class="static_hidden"><geom contype="1" conaffinity="4" group="3"/></default>
  <default class="table"><geom contype="9" conaffinity="4" group="3"/></default>
  <default class="object"><geom contype="2" conaffinity="5" group="0"/></default>
  <default class="object_hidden"><geom contype="2" conaffinity="5" group="3"/></default>
  <default class="support"><geom contype="1" conaffinity="13" group="0"/></default>
  <default class="support_hidden"><geom contype="1" conaffinity="13" group="3"/></default>
  <default class="rim"><geom contype="2" conaffinity="12" group="0"/></default>
  <default class="gripper"><geom contype="4" conaffinity="0" group="0" friction="1.5 0.02 0.002"/></default>
  <default class="visual"><geom contype="0" conaffinity="0" group="1" mass="0"/></default>
</default>
"""

KEEP_INERTIA = "<!-- keep geom inertia -->"  # right after a free body's <body> tag: `isotropic_inertia` skips it
_FREE_BODY = re.compile(r'<body name="([^"]+)"><freejoint name="[^"]+"/>')


def isotropic_inertia(mjcf: str, free_bodies_xml: str) -> str:
    """``mjcf`` with every free body of ``free_bodies_xml`` given an explicit *isotropic* inertia: the mass and
    centre of mass its geoms give, and all three principal moments set to their mean.

    Why: MJX's integrators (``implicitfast`` included) apply the gyroscopic force ω × Iω explicitly, which pumps
    energy into a body spinning about a non-principal axis of an unequal inertia; for these small objects
    (moments ~1e-4 kg·m²) at the 5 ms step, a spin of ≳ 30 rad/s — what a random swipe of the gripper gives a box —
    grows exponentially (×10 per ~0.1 s) until the state is non-finite. MuJoCo C integrates the same model stably,
    so this is the MJX integrator, not the contact model. With equal moments ω × Iω = 0: nothing to pump, whatever
    the spin. Mass and centre of mass (what grasps, pushes and resting contacts feel most) are unchanged; each
    moment becomes the mean of the three (for the slimmest item, a bottle, its axial moment grows ~6×, the others
    shrink ~0.7×), which the scripted experts do not notice (bench/results/physics_stability_cpu.md).
    """
    model = mujoco.MjModel.from_xml_string(mjcf)
    for name in _FREE_BODY.findall(free_bodies_xml):
        body = model.body(name)
        moment = float(np.mean(body.inertia))
        inertial = (f'<inertial pos="{" ".join(f"{v:.9g}" for v in body.ipos)}" mass="{float(body.mass[0]):.9g}" '
                    f'diaginertia="{moment:.9g} {moment:.9g} {moment:.9g}"/>')
        head = f'<body name="{name}"><freejoint name="{name}_joint"/>'
        if head not in mjcf:
            raise ValueError(f"free body {name!r}: expected {head!r} in the model")
        mjcf = mjcf.replace(head, head + inertial, 1)
    return mjcf


MAX_CONTACT_POINTS = 64  # the default contact budget (`contact_points`)
_CONTACT_POINTS = re.compile(r"<!-- max_contact_points (\d+) -->")


def contact_points(count: int) -> str:
    """A marker for a suite's static MJCF that sets its ``max_contact_points`` (default ``MAX_CONTACT_POINTS``).

    Why per suite: MJX gives every one of these contacts four constraint rows (pyramidal cone, condim 3) whether
    it touches or not, and the Newton solver's Hessian costs rows × nv²; a contact that does not touch has a zero
    row, so a budget above what can touch at once is pure cost. MJX keeps the most penetrating contacts, so a
    budget at or above the number touching at once changes nothing (bench/results/envs_cpu.md).
    """
    return f"<!-- max_contact_points {int(count)} -->"


AGENTVIEW_CAMERA = '<camera name="agentview" pos="0.8 0 0.65" xyaxes="0 1 0 -0.607 0 0.794" fovy="45"/>'


def assemble(name: str, static_xml: str, free_bodies_xml: str, gripper_xml: str, mocap_xml: str,
             equality_xml: str, actuator_xml: str, timestep: float) -> str:
    """The full MJCF of a scene.

    ``max_geom_pairs``/``max_contact_points`` bound how many candidate pairs/contacts MJX processes per
    collision function (it keeps the closest): this is what keeps many-object scenes fast. MuJoCo C ignores them.
    A `contact_points` marker in ``static_xml`` sets the contact budget of a suite.
    The free bodies of ``free_bodies_xml`` get isotropic inertias (`isotropic_inertia`: MJX stability).
    """
    return isotropic_inertia(_mjcf(name, static_xml, free_bodies_xml, gripper_xml, mocap_xml, equality_xml,
                                   actuator_xml, timestep), free_bodies_xml)


def _mjcf(name: str, static_xml: str, free_bodies_xml: str, gripper_xml: str, mocap_xml: str,
          equality_xml: str, actuator_xml: str, timestep: float) -> str:
    budget = _CONTACT_POINTS.search(static_xml)
    max_contact_points = int(budget.group(1)) if budget else MAX_CONTACT_POINTS
    return f"""
<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" iterations="6" ls_iterations="8" integrator="implicitfast" cone="pyramidal"/>
  <custom>
    <numeric name="max_geom_pairs" data="24"/>
    <numeric name="max_contact_points" data="{max_contact_points}"/>
  </custom>
  <visual><global offwidth="256" offheight="256"/></visual>
  <asset><material name="default" rgba="1 1 1 1"/></asset>
  {_DEFAULTS}
  <worldbody>
    <light name="sun" pos="0.3 -0.3 2" dir="-0.2 0.2 -1" directional="true"/>
    {AGENTVIEW_CAMERA}
    {static_xml}
    {mocap_xml}
    {gripper_xml}
    {free_bodies_xml}
  </worldbody>
  <equality>{equality_xml}</equality>
  <actuator>{actuator_xml}</actuator>
</mujoco>
"""
