"""Evaluation throughput on a CPU: episodes per second under MuJoCo C physics (`envs.rollout_c`) against MJX
(`envs.rollout`), side by side in one run, with where the C rollout's time goes and the limit MuJoCo C sets.

    python -m bench.rollouts --checkpoint spatial=RUN_DIR --out bench/results/rollouts_cpu.md
    python -m bench.rollouts --suites spatial --episodes 50 --policies expert       # a quick look

For each suite, policy (the scripted expert; a trained checkpoint, ``--checkpoint SUITE=RUN_DIR``) and episode
count (tasks × trials, the fixed evaluation states): the C rollout runs the whole batch at once; MJX runs it in
batches of ``--mjx-batch`` episodes through one compiled program (as `envs.evaluate` does on a CPU), compile
time reported apart. Rates are per wall second and per CPU-second of the process (all threads): on a shared
machine the CPU time is what the work cost. The limit, per CPU-second: the physics steps the C episodes took, at
MuJoCo C's single-thread rate on these same episodes (a ``threads=1`` C rollout of the smallest count); per wall
second on idle cores it is that times the cores.
"""

from __future__ import annotations

import argparse
import operator
import os
import platform as host
import time

import jax
import mujoco
import mujoco.rollout  # a submodule: `import mujoco` alone does not load it
import numpy as np

import envs
from envs import experts, rollout, rollout_c
from envs.evaluate import initial_state_batch
from envs.physics_c import BatchPhysics, default_threads
from mee_jax import platform

PHASES = ("setup", "command", "physics", "conclude")


def _expert(suite: str):
    """(env without cameras, the scripted expert, no carry maker)."""
    env = envs.make(suite, render=False)
    return env, experts.expert_policy(env), None


def _checkpoint(suite: str, run_dir: str):
    """(env as the run's policy observes it, the policy, a maker of its initial carry for N envs)."""
    from mee_jax.evaluation.report import _suite_env_and_policy
    from mee_jax.training.run import load_run

    run = load_run(run_dir)
    env, policy = _suite_env_and_policy(run, suite, None)
    params = jax.device_put(run.params)
    return env, policy, lambda num: policy.initial_carry(params, num)


def _c_rollout(env, policy, carry_for, states, threads=None):
    """(wall seconds, CPU seconds, success, timings) of one C rollout of ``states``."""
    timings: dict[str, float] = {}
    num = states.done.shape[0]
    carry = carry_for(num) if carry_for else None
    began, began_cpu = time.perf_counter(), time.process_time()
    result = rollout_c.rollout(env, policy, states, env.max_steps, jax.random.PRNGKey(0), policy_carry=carry,
                               threads=threads, timings=timings)
    success = np.asarray(result.success)
    return time.perf_counter() - began, time.process_time() - began_cpu, success, timings


def _mjx_rollouts(env, policy, carry_for, states, batch, max_batches=None):
    """(compile-and-first-batch seconds, wall and CPU seconds of all batches once compiled, success) under
    MJX; with ``max_batches``, only that many batches are timed (the times are then of those episodes)."""
    num = states.done.shape[0]
    # Strided batches, each of every task's episodes alike (the states are task-major), so that a few timed
    # batches stand for all of them.
    count = num // batch
    parts = [np.arange(first, num, count) for first in range(count)][:max_batches]

    def run(part):
        sub = rollout.spread_over_devices(jax.tree.map(operator.itemgetter(part), states))
        carry = carry_for(part.size) if carry_for else None
        return np.asarray(rollout.rollout(env, policy, sub, env.max_steps, jax.random.PRNGKey(0),
                                          policy_carry=carry).success)

    began = time.perf_counter()
    run(parts[0])
    first = time.perf_counter() - began
    began, began_cpu = time.perf_counter(), time.process_time()
    success = np.concatenate([run(part) for part in parts])
    return first, time.perf_counter() - began, time.process_time() - began_cpu, success


def mujoco_rollout_physics(env, states, control_steps: int, threads: int) -> tuple[float, float]:
    """Physics-only CPU seconds of ``control_steps`` control steps holding the initial controls, (own threads,
    ``mujoco.rollout`` with one ``MjData`` per thread); the latter without the forward pass per control step
    that the predicates and cameras would still need."""
    model, num = env.mj_model, states.done.shape[0]
    fields = [np.asarray(getattr(states.data, name), np.float64)
              for name in ("qpos", "qvel", "mocap_pos", "mocap_quat", "ctrl")]
    with BatchPhysics(model, num, states.data._impl.contact.dist.shape[-1], cameras=False,
                      threads=threads) as batch:
        batch.load(*fields)
        began = time.process_time()
        for _ in range(control_steps):
            batch.step(fields[2], fields[3], fields[4], np.ones(num, bool), env.substeps)
        own = time.process_time() - began
        full = mujoco.mjtState.mjSTATE_FULLPHYSICS
        spec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT
        size = mujoco.mj_stateSize(model, full)
        initial = np.zeros((num, size))
        for index, data in enumerate(batch.datas):
            mujoco.mj_getState(model, data, initial[index], full)
        control = np.zeros((num, env.substeps, mujoco.mj_stateSize(model, spec)))
        for index, data in enumerate(batch.datas):
            row = np.zeros(control.shape[-1])
            mujoco.mj_getState(model, data, row, spec)
            control[index] = row
        datas = [mujoco.MjData(model) for _ in range(threads)]
        began = time.process_time()
        state = initial
        for _ in range(control_steps):
            state, _ = mujoco.rollout.rollout(model, datas, state, control, control_spec=spec, nstep=env.substeps,
                                              persistent_pool=True)
            state = state[:, -1]
        return own, time.process_time() - began


def main() -> None:
    platform.configure()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", default="spatial,goal")
    parser.add_argument("--episodes", default="50,500", help="episodes per evaluation (a multiple of the tasks)")
    parser.add_argument("--policies", default="expert,checkpoint")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="SUITE=RUN_DIR",
                        help="the trained policy of a suite (repeatable)")
    parser.add_argument("--mjx-batch", type=int, default=50)
    parser.add_argument("--no-mjx", action="store_true", help="C rows only")
    parser.add_argument("--mjx-batches", type=int, help="time only this many MJX batches per row (rates of those "
                        "episodes; on a small CPU, MJX takes minutes per batch)")
    parser.add_argument("--out", help="markdown file to write")
    args = parser.parse_args()
    checkpoints = dict(item.split("=", 1) for item in args.checkpoint)
    counts = sorted(int(n) for n in args.episodes.split(","))
    cores = default_threads()
    lines = [(f"Device: {jax.default_backend()} ({host.machine()}, {cores} cores, jax {jax.__version__}, mujoco "
             f"{mujoco.__version__}); load average at start {os.getloadavg()[0]:.1f}."), ""]

    def emit(line: str) -> None:
        """Prints a line and rewrites ``--out`` with every line so far: a row measured is never lost."""
        print(line, flush=True)
        lines.append(line)
        if args.out:
            with open(args.out, "w") as f:
                f.write("\n".join(lines) + "\n")

    emit("Episodes per second of wall time and per CPU-second (this process, all threads; on a shared machine the "
         "CPU time is what the work cost). The limit: the C episodes' physics steps at MuJoCo C's single-thread "
         "rate per CPU-second (× the cores per wall second on idle cores).")
    emit("")
    emit("| suite | policy | episodes | C ep/s | MJX ep/s | C / MJX | C ep/CPU-s | MJX ep/CPU-s | C / MJX (CPU) "
         "| MJX compile (s) | C limit ep/CPU-s | C / limit (CPU) | C CPU-s: setup / policy+command / physics / "
         "conclude | success C / MJX |")
    emit("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|")
    for suite in args.suites.split(","):
        for kind in args.policies.split(","):
            if kind == "checkpoint" and suite not in checkpoints:
                continue
            env, policy, carry_for = _expert(suite) if kind == "expert" else _checkpoint(suite, checkpoints[suite])
            single_rate = None
            for episodes in counts:
                trials = episodes // env.num_tasks
                states = initial_state_batch(env, trials, physics="c")
                _c_rollout(env, policy, carry_for, jax.tree.map(lambda x: x[:1], states))  # compile the JAX side
                _c_rollout(env, policy, carry_for, states)  # and for this batch shape
                if single_rate is None:  # physics steps per CPU-second of one thread, on these episodes
                    single = _c_rollout(env, policy, carry_for, states, threads=1)[3]
                    single_rate = single["physics_steps"] / single["physics_cpu"]
                seconds, cpu_seconds, success_c, timings = _c_rollout(env, policy, carry_for, states)
                # The limit in CPU-seconds: every core stepping physics at the single-thread rate.
                limit = episodes / (timings["physics_steps"] / single_rate)
                mjx_rate = mjx_cpu_rate = compile_s = float("nan")
                success_mjx = np.array([np.nan])  # no MJX row
                if not args.no_mjx:
                    mjx_states = initial_state_batch(env, trials, physics="mjx")
                    batch = min(args.mjx_batch, episodes)
                    first, mjx_seconds, mjx_cpu, success_mjx = _mjx_rollouts(env, policy, carry_for, mjx_states,
                                                                             batch, args.mjx_batches)
                    # The first batch's time less that of a compiled batch.
                    mjx_rate, mjx_cpu_rate = success_mjx.size / mjx_seconds, success_mjx.size / mjx_cpu
                    compile_s = first - mjx_seconds * batch / success_mjx.size
                phases = " / ".join(f"{timings.get(name + '_cpu', 0.0):.2f}" for name in PHASES)
                c_rate, c_cpu_rate = episodes / seconds, episodes / cpu_seconds
                emit(f"| {suite} | {kind} | {episodes} | {c_rate:.1f} | {mjx_rate:.2f} | {c_rate / mjx_rate:.0f}× | "
                     f"{c_cpu_rate:.1f} | {mjx_cpu_rate:.2f} | {c_cpu_rate / mjx_cpu_rate:.0f}× | {compile_s:.0f} | "
                     f"{limit:.1f} | {c_cpu_rate / limit:.2f} | {phases} | {success_c.mean():.1%} / "
                     f"{np.nanmean(success_mjx):.1%} ({success_mjx.size} episodes) |")
            emit(f"<!-- {suite} {kind}: MuJoCo C single-thread rate on these episodes {single_rate:,.0f} physics "
                 "steps per CPU-second -->")
    states = initial_state_batch(envs.make("spatial", render=False), 5, physics="c")
    own, library = mujoco_rollout_physics(envs.make("spatial", render=False), states, 20, cores)
    emit("")
    emit(f"Physics only, Spatial, 50 environments × 20 control steps holding still, {cores} threads: one MjData per "
         f"environment on our threads {own:.2f} CPU-s; `mujoco.rollout` (one MjData per thread) {library:.2f} CPU-s "
         "before the forward pass it would still need per control step for the kinematics and contacts.")
    emit(f"Load average at the end {os.getloadavg()[0]:.1f}.")


if __name__ == "__main__":
    main()
