"""The Bridge suite's scripted experts: success on the 24 evaluation episodes of each task and on fresh layouts,
with the rollout's compile time and control steps per second.

    python -m bench.bridge_experts --fresh 24 --batch 8 --physics c --out bench/results/bridge_experts_cpu.md

``--physics`` picks the engine (`envs.physics`: MuJoCo C by default on a CPU, MJX on an accelerator). Episodes
run in batches of ``--batch`` (one compiled rollout serves them all); a batch runs until its slowest episode
ends, so steps/s counts the control steps actually simulated (batch × the batch's longest episode).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import time

import jax
import numpy as np

import envs
from envs import experts, physics
from envs.core import EVALUATION_SEED
from mee_jax import platform as product_platform


def run_episodes(env, policy, states, batch: int, timing: dict, engine: str) -> tuple[np.ndarray, np.ndarray]:
    """(success (N,), length (N,)) of ``policy`` from ``states`` (N episodes), ``batch`` at a time, under physics
    ``engine``. Pass the same ``policy`` object every time: the rollout is compiled for it (a new one would
    compile again)."""
    rollout = physics.rollout_function(engine)
    total = states.done.shape[0]
    success, length = [], []
    for first in range(0, total, batch):
        indices = np.arange(first, first + batch) % total  # a short last batch is padded with repeats
        part = jax.tree.map(lambda x, indices=indices: x[indices], states)
        began = time.perf_counter()
        result = rollout(env, policy, part, env.max_steps, jax.random.PRNGKey(first))
        jax.block_until_ready(result)
        seconds = time.perf_counter() - began
        if "compile_s" not in timing:
            timing["compile_s"] = seconds  # the first call compiles (and runs once)
        else:
            timing["run_s"] = timing.get("run_s", 0.0) + seconds
            timing["steps"] = timing.get("steps", 0) + batch * int(np.max(result.length))
        keep = slice(0, min(batch, total - first))
        success.append(np.asarray(result.success)[keep])
        length.append(np.asarray(result.length)[keep])
    return np.concatenate(success), np.concatenate(length)


def main() -> None:
    product_platform.configure()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fresh", type=int, default=24, help="fresh layouts per task (seed --fresh-seed)")
    parser.add_argument("--fresh-seed", type=int, default=1)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--physics", choices=physics.PHYSICS, default=physics.default_physics(),
                        help="physics engine (default: MuJoCo C on a CPU, MJX on an accelerator)")
    parser.add_argument("--out", help="markdown file to write")
    args = parser.parse_args()
    if args.fresh_seed == EVALUATION_SEED:
        parser.error(f"--fresh-seed must differ from the evaluation seed {EVALUATION_SEED}")

    env = envs.make("bridge", render=False, training_tasks=True)  # the four evaluated tasks, then the distractors
    policy = experts.expert_policy(env)
    timing: dict = {}
    rows = []
    for task in range(env.num_tasks):
        fixed = physics.initial_states(env, task, env.evaluation_episodes, physics=args.physics)
        sets = [("evaluation grid", fixed)]
        if args.fresh:
            sets.append((f"fresh (seed {args.fresh_seed})",
                         physics.initial_states(env, task, args.fresh, args.fresh_seed, physics=args.physics)))
        for label, states in sets:
            success, length = run_episodes(env, policy, states, args.batch, timing, args.physics)
            instruction = env.instructions[task] + (" (distractor)" if task >= len(envs.suite_instructions("bridge"))
                                                    else "")
            rows.append((task, instruction, label, int(success.sum()), success.size,
                         float(np.mean(length[success])) if success.any() else float("nan")))
            print(f"task {task} {label}: {int(success.sum())}/{success.size}", flush=True)

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], check=False, capture_output=True,
                            text=True).stdout.strip()
    lines = [
        "# Bridge experts",
        "",
        (f"`python -m bench.bridge_experts --fresh {args.fresh} --batch {args.batch} --physics {args.physics}` at "
         f"{commit}, {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} CPU cores, "
         f"{jax.devices()[0].platform} ({jax.device_count()} device(s))."),
        "",
        "| task | instruction | episodes | success | mean length (steps) |",
        "|---|---|---|---|---|",
    ]
    for task, instruction, label, wins, total, mean_length in rows:
        lines.append(f"| {task} | {instruction} | {label} | {wins}/{total} | {mean_length:.1f} |")
    steps_per_s = timing.get("steps", 0) / timing["run_s"] if timing.get("run_s") else float("nan")
    lines += ["", (f"Rollout compile (first batch, compile + run): {timing['compile_s']:.0f} s; afterwards "
                   f"{steps_per_s:.1f} control steps/s at batch {args.batch} (each control step = "
                   f"{env.substeps} physics steps).")]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
