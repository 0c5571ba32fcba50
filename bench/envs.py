"""Environment throughput: control steps per second of the MJX suites at several batch sizes, with and without
the two cameras, plus the cameras alone, compile times, and MuJoCo C stepping the same model for reference.

    python -m bench.envs --out bench/results/envs.md                       # GPU: batches 1,64,1024,4096
    python -m bench.envs --batches 1,64 --steps 10 --out /tmp/envs_cpu.md  # a small CPU run
    python -m bench.envs --suites goal,long --batches 1 --steps 5           # the articulated scenes only

A control step is 0.05 s of simulated time = 10 physics steps (Bridge: 0.2 s = 40); actions are uniform random in
[-1, 1]^7.
Anchor (MuJoCo Playground, PandaPickCubeCartesian, RTX 4090, 1024 envs): ~64k env steps/s state-only, ~37k with
64-px rendering.
"""

from __future__ import annotations

import os
import sys

if __package__ in (None, ""):  # run as a file: import the repository's `envs`, not this file
    sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from envs.xla_cpu import CPU_SCHEDULER_FLAG  # importing jax does not start XLA yet

# One XLA device: the benchmark measures one batched program (mee_jax.platform.configure would split the CPU cores).
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + CPU_SCHEDULER_FLAG).strip()

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import envs
from envs import camera

# What a batch too large for the device raises (XLA's RESOURCE_EXHAUSTED, or the host's); any other error is a bug.
OUT_OF_MEMORY = (jax.errors.JaxRuntimeError, MemoryError)


def _timed(compiled, *args, repeats: int) -> float:
    """Best wall time of ``repeats`` calls (seconds)."""
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - start)
    return best


def compile_steps(env, batch: int, steps: int):
    """(compiled, its arguments, compile seconds) of ``steps`` vmapped control steps of random actions in one
    scan, from ``batch`` resets (env i plays task i mod the suite's tasks)."""
    tasks = jnp.arange(batch) % env.num_tasks
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch), tasks)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, batch, 7), minval=-1.0, maxval=1.0)

    def run(states, actions):
        return jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a), None), states, actions)[0].obs["state"]

    start = time.perf_counter()
    compiled = jax.jit(run).lower(states, actions).compile()
    return compiled, (states, actions), time.perf_counter() - start


def bench_steps(env, batch: int, steps: int, repeats: int) -> tuple[float, float]:
    """(compile seconds, control steps per second) of ``steps`` vmapped env steps in one scan."""
    compiled, call_args, compile_seconds = compile_steps(env, batch, steps)
    return compile_seconds, batch * steps / _timed(compiled, *call_args, repeats=repeats)


def bench_cameras(env, batch: int, repeats: int) -> tuple[float, float]:
    """(compile seconds, frames per second) of rendering both cameras, without physics."""
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), batch), jnp.zeros(batch, jnp.int32))

    def render_all(data):
        return [jax.vmap(lambda d, cam=cam: camera.render(env.scene_geoms, cam, d))(data)
                for cam in env.cameras.values()]

    start = time.perf_counter()
    compiled = jax.jit(render_all).lower(states.data).compile()
    compile_seconds = time.perf_counter() - start
    return compile_seconds, batch / _timed(compiled, states.data, repeats=repeats)


def bench_mujoco_c(env, physics_steps: int = 2000) -> float:
    """Physics steps per second of MuJoCo C on one thread, from a reset state, with the gripper held open."""
    state = env.reset(jax.random.PRNGKey(0), 0)
    data = mujoco.MjData(env.mj_model)
    data.qpos[:] = np.asarray(state.data.qpos)
    data.mocap_pos[:] = np.asarray(state.data.mocap_pos)
    data.mocap_quat[:] = np.asarray(state.data.mocap_quat)
    data.ctrl[:] = np.asarray(state.data.ctrl)
    start = time.perf_counter()
    for _ in range(physics_steps):
        mujoco.mj_step(env.mj_model, data)
    return physics_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", default="spatial,object,goal,long")
    parser.add_argument("--batches", default="1,64,1024,4096")
    parser.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--out", help="markdown file to write")
    args = parser.parse_args()

    device = jax.devices()[0]
    header = (f"Device: {device.platform} — {device.device_kind} (jax {jax.__version__}, mujoco {mujoco.__version__}, "
              f"{platform.processor() or platform.machine()}); {args.image_size}×{args.image_size} cameras; "
              f"1 control step = 10 physics steps (Bridge: 40, at its 5 Hz).\n")
    rows = ["| suite | what | batch | compile (s) | control steps/s | physics steps/s |",
            "|---|---|---:|---:|---:|---:|"]

    def emit(row: str) -> None:
        rows.append(row)
        print(row, flush=True)

    print(header)
    for suite in args.suites.split(","):
        rendered = envs.make(suite, image_size=args.image_size)
        state_only = envs.make(suite, render=False)
        c_rate = bench_mujoco_c(state_only)
        emit(f"| {suite} | MuJoCo C, 1 thread | 1 | – | {c_rate / state_only.substeps:,.0f} | {c_rate:,.0f} |")
        for batch in map(int, args.batches.split(",")):
            cameras = f"{len(rendered.cameras)} camera{'s' if len(rendered.cameras) > 1 else ''}"
            for label, env in ((f"physics + {cameras}", rendered), ("physics only", state_only)):
                try:
                    compile_seconds, rate = bench_steps(env, batch, args.steps, args.repeats)
                    emit(f"| {suite} | MJX {label} | {batch} | {compile_seconds:.1f} | {rate:,.0f} | "
                         f"{rate * env.substeps:,.0f} |")
                except OUT_OF_MEMORY as error:  # at the largest batches
                    emit(f"| {suite} | MJX {label} | {batch} | – | failed: {type(error).__name__} | – |")
            try:
                compile_seconds, frames = bench_cameras(rendered, batch, args.repeats)
                emit(f"| {suite} | {cameras} only (frames/s) | {batch} | {compile_seconds:.1f} | {frames:,.0f} | – |")
            except OUT_OF_MEMORY as error:
                emit(f"| {suite} | {cameras} only | {batch} | – | failed: {type(error).__name__} | – |")
    table = header + "\n" + "\n".join(rows) + "\n"
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(table)


if __name__ == "__main__":
    main()
