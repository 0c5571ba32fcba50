"""What MJX's collision driver will compute for each suite: candidate geom pairs per collision function and per
kind of body, how many of them it actually evaluates (after the ``max_geom_pairs`` cull), the contact and
constraint counts the solver sees, and the solver settings.

    python -m bench.collisions                      # every suite
    python -m bench.collisions --suites goal,long

Why: MJX has no dynamic broadphase; it runs each collision function (box–box, plane–box, ...) on a static list of
candidate pairs, so the cost of a step follows these counts, not the number of contacts. The pairs are
enumerated with MJX's own ``geom_pairs`` (contype/conaffinity, weld and parent filtering, ``<exclude>``,
``<pair>``); groups with a plane are never culled. Runs MuJoCo only (no JAX compile): a second or two.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys

if __package__ in (None, ""):  # run as a file: import the repository's `envs`, not this file
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

import mujoco
from mujoco import mjx
from mujoco.mjx._src import collision_driver  # the pair enumeration MJX itself uses

import envs
from envs.suites import SUITES

_GRIPPER_BODIES = ("gripper", "finger_left", "finger_right")


def _type_name(geom_type: int) -> str:
    return mujoco.mjtGeom(geom_type).name.removeprefix("mjGEOM_").lower()


def _numeric(model: mujoco.MjModel, name: str) -> int:
    index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    return int(model.numeric_data[index]) if index >= 0 else -1


def body_kind(model: mujoco.MjModel, suite: str, geom: int) -> str:
    """gripper | table | moving part (a fixture's drawer, knob, door) | object (free body) | fixture (mocap)."""
    spec = SUITES[suite]
    body = model.body(model.geom_bodyid[geom]).name
    if body in _GRIPPER_BODIES:
        return "gripper"
    if model.geom(geom).name == "table_plane":
        return "table"
    if body in {a.body for a in spec.articulations}:
        return "moving part"
    if body in {o.name for o in spec.objects}:
        return "object"
    return "fixture"


def report(suite: str) -> str:
    """A markdown block of ``suite``'s counts."""
    model = envs.make(suite, render=False).mj_model
    max_pairs = _numeric(model, "max_geom_pairs")
    by_type, by_kind = collections.Counter(), collections.Counter()
    for geom1, geom2, _ in collision_driver.geom_pairs(model):
        by_type[tuple(sorted((_type_name(model.geom_type[geom1]), _type_name(model.geom_type[geom2]))))] += 1
        by_kind[tuple(sorted((body_kind(model, suite, geom1), body_kind(model, suite, geom2))))] += 1
    data = mjx.make_data(model)
    colliding = int(((model.geom_contype | model.geom_conaffinity) > 0).sum())
    option = model.opt
    lines = [
        f"### {suite}",
        "",
        (f"{model.ngeom} geoms ({colliding} colliding), {model.nbody} bodies, nv = {model.nv}; solver "
        f"{mujoco.mjtSolver(option.solver).name.removeprefix('mjSOL_').lower()}, {option.iterations} iterations, "
        f"{option.ls_iterations} line-search iterations, "
        f"{mujoco.mjtIntegrator(option.integrator).name.removeprefix('mjINT_').lower()}, "
        f"{mujoco.mjtCone(option.cone).name.removeprefix('mjCONE_').lower()} cone; caps: max_geom_pairs "
        f"{max_pairs}, max_contact_points {_numeric(model, 'max_contact_points')}; MJX ncon = {data._impl.ncon}, "
        f"nefc = {data._impl.nefc}."),
        "",
        "| pair type | candidate pairs | evaluated |",
        "|---|---:|---:|",
    ]
    for (type1, type2), count in sorted(by_type.items(), key=lambda item: -item[1]):
        culled = max_pairs > -1 and "plane" not in (type1, type2)
        lines.append(f"| {type1}–{type2} | {count} | {min(count, max_pairs) if culled else count} |")
    lines += ["", "| bodies | candidate pairs |", "|---|---:|"]
    lines += [f"| {a}–{b} | {count} |" for (a, b), count in sorted(by_kind.items(), key=lambda item: -item[1])]
    lines.append(f"| total | {sum(by_kind.values())} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", default=",".join(envs.SUITES))
    args = parser.parse_args()
    print("\n".join(report(suite) for suite in args.suites.split(",")))


if __name__ == "__main__":
    main()
