"""Evaluate a policy's task success rates on the MJX task suites.

    python eval.py --policy expert --suites spatial,object --trials 50 --out results.json
    python eval.py --checkpoint RUN_DIR --suites spatial --trials 50 --out results.json [--image-noise gaussian]
    python eval.py --checkpoint RUN_DIR --suites spatial --trials 5 --videos 3     # + GIFs of 3 episodes
    python eval.py --checkpoint RUN_DIR --suites spatial --trials 5 --videos 3 --video-format mp4   # MP4s
    python eval.py --policy expert --suites spatial --physics mjx       # MJX physics instead of MuJoCo C

Prints per-task and per-suite success and writes the JSON report (``envs.evaluate.evaluate_suites``'s schema,
with a Wilson 95% interval ``ci95`` per task and suite for checkpoints). ``--seed`` other than 0 draws initial
states other than the fixed evaluation set; ``--image-noise`` corrupts the policy's camera images (the paper's
zero-shot robustness test). ``--replan-steps``, ``--temporal-ensemble`` and ``--binarize-gripper`` override
how the checkpoint's predicted action chunks are executed (default: as its config says). ``--physics`` picks
the engine (``envs.physics``: ``c``, MuJoCo C on the CPU's threads, the default on a CPU; ``mjx``, the default on
an accelerator); the report records it per suite. A checkpoint's success
on the fixed states, executed as trained, also goes to its run's TensorBoard log at the checkpoint's step.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import envs
from envs import evaluate, experts
from envs.physics import PHYSICS
from envs.video import VIDEO_FORMATS, require_writer
from mee_jax import platform, watchdog
from mee_jax.data.cache import cache_dir
from mee_jax.evaluation.report import (
    add_intervals,
    evaluate_run,
    format_bridge_table,
    format_table,
    record_run_videos,
)
from mee_jax.evaluation.tensorboard import log_evaluation
from mee_jax.training.run import PARAMETER_CHOICES

POLICIES = {"expert": experts.expert_policy}


def _at_least(minimum: float, kind: type):
    """An argparse type: a finite ``kind`` number >= ``minimum`` (argparse names the flag in the error)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number ({kind.__name__}), got {text!r}") from None
        if not math.isfinite(value):  # nan compares false with every bound, inf passes a lower one
            raise argparse.ArgumentTypeError(f"must be a finite number, got {value}")
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def build_parser() -> argparse.ArgumentParser:
    """The command line's parser: every flag's type checks its value when it is parsed, before any work."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--policy", choices=sorted(POLICIES), help="a built-in policy")
    source.add_argument("--checkpoint", help="a training run directory (its latest checkpoint)")
    parser.add_argument("--image-noise", choices=("motion_blur", "salt_and_pepper", "gaussian"), default=None)
    parser.add_argument("--suites", default="spatial,object", help="comma-separated suite names")
    parser.add_argument("--step", type=_at_least(0, int), help="--checkpoint: evaluate this saved step (default: the latest)")
    parser.add_argument("--params", choices=PARAMETER_CHOICES, default="deployed",
                        help="--checkpoint: which parameters (deployed: the moving average of a run trained with "
                             "--ema-decay, else the last step's; raw: the last step's; ema: the average)")
    parser.add_argument("--trials", type=_at_least(1, int), default=50,
                        help="initial states per task (bridge: at most its 24 fixed episodes with --seed 0)")
    parser.add_argument("--seed", type=int, default=0, help="initial-state seed (0 = the fixed evaluation set)")
    parser.add_argument("--out", help="JSON report path")
    parser.add_argument("--videos", type=_at_least(0, int), default=0,
                        help="checkpoints: also write videos of trial 0 of the first N tasks of each suite")
    parser.add_argument("--video-format", choices=VIDEO_FORMATS, default="gif",
                        help="file format of the videos (mp4: H.264, through imageio-ffmpeg)")
    parser.add_argument("--video-dir", help="where the videos go (default: RUN_DIR/videos)")
    parser.add_argument("--video-size", type=_at_least(8, int),
                        help="camera pixels of the videos of a low-dim policy (default: the run's image size)")
    parser.add_argument("--physics", choices=PHYSICS, default=None,
                        help="physics engine (default: c on a CPU, mjx on an accelerator)")
    parser.add_argument("--tasks-per-batch", type=_at_least(1, int),
                        help="expert only; default: all tasks in one batch; 1 or 2 on a CPU")
    # How the checkpoint's predicted chunks are executed (mee_jax.evaluation.execution); default: its config.
    parser.add_argument("--binarize-gripper", choices=("true", "false"),
                        help="execute the sign of the gripper command")
    parser.add_argument("--replan-steps", type=_at_least(1, int),
                        help="execute N actions of each chunk open loop (N <= the policy's chunk length)")
    parser.add_argument("--temporal-ensemble", type=_at_least(0, float), metavar="M",
                        help="ACT's temporal ensembling, weights exp(-M·i) (0: off; needs --replan-steps 1)")
    parser.add_argument("--adaptive-ensemble", type=_at_least(0, int), metavar="H",
                        help="SimplerEnv's adaptive ensembling over the last H chunks (SimplerEnv: 7; 0: off)")
    parser.add_argument("--adaptive-alpha", type=_at_least(0, float), metavar="A",
                        help="its weights exp(A·cosine to the newest prediction) (SimplerEnv: 0.1)")
    watchdog.add_timeout_flag(parser)
    return parser


def main() -> None:
    platform.configure(compilation_cache=cache_dir() / "xla")
    parser = build_parser()
    args = parser.parse_args()
    binarize = None if args.binarize_gripper is None else args.binarize_gripper == "true"
    execution = {"binarize_gripper": binarize, "replan_steps": args.replan_steps,
                 "temporal_ensemble": args.temporal_ensemble, "adaptive_ensemble": args.adaptive_ensemble,
                 "adaptive_alpha": args.adaptive_alpha}
    execution = {name: value for name, value in execution.items() if value is not None}  # None: the run's

    start = time.time()
    suites = args.suites.split(",")
    if args.videos and not args.checkpoint:
        parser.error("--videos needs --checkpoint (for expert episodes use python -m envs.show)")
    if args.videos:
        try:
            require_writer(args.video_format)
        except ImportError as error:  # before the evaluation, not after it
            parser.error(str(error))
    if (execution or args.params != "deployed") and not args.checkpoint:
        parser.error("--binarize-gripper, --replan-steps, --temporal-ensemble, --adaptive-ensemble, --adaptive-alpha "
                     "and --params need --checkpoint")
    unknown = [name for name in suites if name not in envs.SUITES]
    if unknown:
        parser.error(f"--suites: unknown suite(s) {unknown}; choose from {list(envs.SUITES)}")
    waiting = watchdog.watch("evaluation", f"{args.checkpoint or args.policy} on {args.suites}",
                             timeout=args.stall_timeout)
    if args.checkpoint:
        try:
            with waiting:
                report = evaluate_run(args.checkpoint, suites=suites, trials=args.trials, seed=args.seed,
                                      image_noise=args.image_noise, execution=execution, step=args.step,
                                      params=args.params, physics=args.physics)
        except (FileNotFoundError, ValueError) as error:  # no run there; settings the run cannot take
            parser.error(str(error))
        print(format_table({args.checkpoint: report}))
        if args.seed == 0 and not execution and args.params == "deployed":  # as trained: next to the curves
            print(f"tensorboard: {log_evaluation(args.checkpoint, report, args.image_noise)}")
    else:
        # The expert reads privileged state only, so the cameras are skipped.
        with waiting:
            report = add_intervals(evaluate.evaluate_suites(
                POLICIES[args.policy], suites, args.trials, args.seed, render=args.policy != "expert",
                tasks_per_batch=args.tasks_per_batch, physics=args.physics, on_progress=watchdog.show_progress))
        print(evaluate.format_report(report))
        if "bridge" in report["suites"]:
            print(format_bridge_table({args.policy: report}))
    print(f"({time.time() - start:.0f} s)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    if args.checkpoint and args.videos > 0:
        with watchdog.watch("video recording", args.checkpoint, timeout=args.stall_timeout):
            paths = record_run_videos(args.checkpoint, suites=suites, videos=args.videos,
                                      video_dir=args.video_dir, seed=args.seed, image_noise=args.image_noise,
                                      execution=execution, image_size=args.video_size,
                                      video_format=args.video_format, physics=args.physics)
        for path in paths:
            print(f"video: {path}")


if __name__ == "__main__":
    main()
