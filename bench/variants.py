"""Physics variants of a suite timed side by side: every program is compiled first, then all are timed in
interleaved rounds (best and median), so a busy CPU slows them alike and their ratios hold.

    python -m bench.variants --batches 1,16                       # Spatial, Goal at 64 and at its own budget
    python -m bench.variants --suite goal --variants baseline,iterations,no-contacts,geom-pairs-8,contacts-32
    python -m bench.variants --render --batches 1,16              # with the two 64-px cameras

Each program is ``--steps`` env control steps (10 physics steps each) of uniform random actions in one scan, as
in `bench.envs`. A variant patches the suite's MuJoCo model before ``mjx.put_model``:

* ``baseline``: the model as built; ``spatial``: the Spatial suite's (the reference);
* ``contacts-N``: ``max_contact_points`` = N (``contacts-64`` is every suite's model before the contact budgets);
* ``geom-pairs-N``: ``max_geom_pairs`` = N (box–box pairs evaluated after the broadphase cull);
* ``iterations``: 3 solver and 4 line-search iterations (from 6 and 8);
* ``no-contacts``: contacts disabled (the cost of everything else);
* ``no-moving-part-object``: the fixtures' moving parts (drawers, knob) collide with the gripper only
  (about 100 fewer candidate box–box pairs in Goal).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

if __package__ in (None, ""):  # run as a file: import the repository's `envs`, not this file
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from envs.xla_cpu import CPU_SCHEDULER_FLAG  # importing jax does not start XLA yet

# One XLA device, as in bench.envs: each program is one batched computation.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + CPU_SCHEDULER_FLAG).strip()

import jax
import mujoco
from mujoco import mjx

import envs
from bench.envs import compile_steps

_GRIPPER_BIT = 4  # the gripper's contype (envs.scene)


def _set_numeric(model: mujoco.MjModel, name: str, value: int) -> None:
    model.numeric_data[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)] = value


def _patch(env, variant: str) -> None:
    model = env.mj_model
    if variant.startswith("contacts-"):
        _set_numeric(model, "max_contact_points", int(variant.removeprefix("contacts-")))
    elif variant.startswith("geom-pairs-"):
        _set_numeric(model, "max_geom_pairs", int(variant.removeprefix("geom-pairs-")))
    elif variant == "iterations":
        model.opt.iterations, model.opt.ls_iterations = 3, 4
    elif variant == "no-contacts":
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    elif variant == "no-moving-part-object":
        moving = {mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, a.body) for a in env.suite.articulations}
        for geom in range(model.ngeom):
            if model.geom_bodyid[geom] in moving:
                model.geom_contype[geom], model.geom_conaffinity[geom] = 0, _GRIPPER_BIT
    elif variant != "baseline":
        raise ValueError(f"unknown variant {variant!r}")
    env.mjx_model = mjx.put_model(model)


def make_variant(suite: str, variant: str, render: bool):
    """The env of ``suite`` (``variant == "spatial"``: the Spatial suite) with ``variant`` applied."""
    env = envs.make("spatial" if variant == "spatial" else suite, render=render)
    _patch(env, "baseline" if variant == "spatial" else variant)
    return env


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", default="goal")
    parser.add_argument("--variants", default="spatial,contacts-64,baseline")
    parser.add_argument("--batches", default="1,16")
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--render", action="store_true", help="with the two cameras")
    args = parser.parse_args()

    programs = []
    for batch in map(int, args.batches.split(",")):
        for variant in args.variants.split(","):
            env = make_variant(args.suite, variant, args.render)
            compiled, call_args, seconds = compile_steps(env, batch, args.steps)
            env_steps = batch * args.steps
            jax.block_until_ready(compiled(*call_args))
            label = "spatial" if variant == "spatial" else f"{args.suite}: {variant}"
            print(f"compiled {label}, batch {batch}: {seconds:.1f} s", flush=True)
            programs.append((label, batch, compiled, call_args, seconds, env_steps))
    times = [[] for _ in programs]
    for _ in range(args.rounds):
        for k, (_, _, compiled, call_args, _, _) in enumerate(programs):
            start = time.perf_counter()
            jax.block_until_ready(compiled(*call_args))
            times[k].append(time.perf_counter() - start)
    print(f"\n{'physics + 2 cameras' if args.render else 'physics only'}, {args.steps} control steps per call, "
          f"{args.rounds} interleaved rounds\n")
    print("| variant | batch | compile (s) | control steps/s, best | median |\n|---|---:|---:|---:|---:|")
    for (label, batch, _, _, seconds, env_steps), samples in zip(programs, times):
        print(f"| {label} | {batch} | {seconds:.1f} | {env_steps / min(samples):,.0f} | "
              f"{env_steps / statistics.median(samples):,.0f} |")


if __name__ == "__main__":
    main()
