"""Evaluate a policy's task success rates on the MJX task suites.

    python eval.py --policy expert --suites spatial,object --trials 50 --out results.json
    python eval.py --checkpoint RUN_DIR --suites spatial --trials 50 --out results.json [--image-noise gaussian]
    python eval.py --checkpoint RUN_DIR --suites spatial --trials 5 --videos 3     # + GIFs of 3 episodes

Prints per-task and per-suite success and writes the JSON report (``envs.evaluate.evaluate_suites``'s schema,
with a Wilson 95% interval ``ci95`` per task and suite for checkpoints). ``--seed`` other than 0 draws initial
states other than the fixed evaluation set; ``--image-noise`` corrupts the policy's camera images (the paper's
zero-shot robustness test).
"""

from __future__ import annotations

import os

# MJX programs can hang on small CPUs without this (DESIGN.md); it must be set before JAX is imported.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_concurrency_optimized_scheduler=false").strip()

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import envs  # noqa: E402
from envs import evaluate, experts  # noqa: E402
from mee_jax.evaluation.report import add_intervals, evaluate_run, format_table, record_run_videos  # noqa: E402

POLICIES = {"expert": experts.expert_policy}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--policy", choices=sorted(POLICIES), help="a built-in policy")
    source.add_argument("--checkpoint", help="a training run directory (its latest checkpoint)")
    parser.add_argument("--image-noise", choices=("motion_blur", "salt_and_pepper", "gaussian"), default=None)
    parser.add_argument("--suites", default="spatial,object", help="comma-separated suite names")
    parser.add_argument("--trials", type=int, default=50, help="initial states per task")
    parser.add_argument("--seed", type=int, default=0, help="initial-state seed (0 = the fixed evaluation set)")
    parser.add_argument("--out", help="JSON report path")
    parser.add_argument("--videos", type=int, default=0,
                        help="checkpoints: also write GIFs of trial 0 of the first N tasks of each suite")
    parser.add_argument("--video-dir", help="where the GIFs go (default: RUN_DIR/videos)")
    parser.add_argument("--tasks-per-batch", type=int,
                        help="expert only; default: all tasks in one batch; 1 or 2 on a CPU")
    args = parser.parse_args()

    start = time.time()
    suites = args.suites.split(",")
    if args.videos and not args.checkpoint:
        parser.error("--videos needs --checkpoint (for expert episodes use python -m envs.show)")
    unknown = [name for name in suites if name not in envs.SUITES]
    if unknown:
        parser.error(f"--suites: unknown suite(s) {unknown}; choose from {list(envs.SUITES)}")
    if args.checkpoint:
        try:
            report = evaluate_run(args.checkpoint, suites=suites, trials=args.trials, seed=args.seed,
                                  image_noise=args.image_noise)
        except FileNotFoundError as error:
            parser.error(str(error))
        print(format_table({args.checkpoint: report}))
    else:
        # The expert reads privileged state only, so the cameras are skipped.
        report = add_intervals(evaluate.evaluate_suites(
            POLICIES[args.policy], suites, args.trials, args.seed, render=args.policy != "expert",
            tasks_per_batch=args.tasks_per_batch))
        print(evaluate.format_report(report))
    print(f"({time.time() - start:.0f} s)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    if args.checkpoint and args.videos > 0:
        for path in record_run_videos(args.checkpoint, suites=suites, videos=args.videos, video_dir=args.video_dir,
                                      seed=args.seed, image_noise=args.image_noise):
            print(f"video: {path}")


if __name__ == "__main__":
    main()
