"""Evaluate a policy's task success rates on the MJX task suites.

    python eval.py --policy expert --suites spatial,object --trials 50 --out results.json

Prints per-task and per-suite success and writes the JSON report of `envs.evaluate.evaluate_suites`.
``--seed`` other than 0 draws initial states other than the fixed evaluation set.
"""

from __future__ import annotations

import os

# MJX programs can hang on small CPUs without this (DESIGN.md); it must be set before JAX is imported.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_concurrency_optimized_scheduler=false").strip()

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

from envs import evaluate, experts  # noqa: E402

POLICIES = {"expert": experts.expert_policy}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=sorted(POLICIES), required=True)
    parser.add_argument("--suites", default="spatial,object", help="comma-separated suite names")
    parser.add_argument("--trials", type=int, default=50, help="initial states per task")
    parser.add_argument("--seed", type=int, default=0, help="initial-state seed (0 = the fixed evaluation set)")
    parser.add_argument("--out", help="JSON report path")
    parser.add_argument("--tasks-per-batch", type=int, help="default: all tasks in one batch; 1 or 2 on a CPU")
    args = parser.parse_args()

    start = time.time()
    # The expert reads privileged state only, so the cameras are skipped.
    report = evaluate.evaluate_suites(POLICIES[args.policy], args.suites.split(","), args.trials, args.seed,
                                      render=args.policy != "expert", tasks_per_batch=args.tasks_per_batch)
    print(evaluate.format_report(report))
    print(f"({time.time() - start:.0f} s)")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
