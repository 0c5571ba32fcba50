"""Train a policy with MSE + MEE on an MJX task suite, then evaluate it.

    python train.py                                   # the demo preset: CPU, minutes, prints a success table
    python train.py --preset paper-small --loss tmee --alpha 1.0 --workdir runs/spatial_tmee
    python train.py --workdir runs/spatial_tmee --preset paper-small --loss tmee --alpha 1.0 --resume

Every field of mee_jax.training.config.TrainConfig is a flag (--field-name value). Multi-host: start one process
per host with --distributed (jax.distributed.initialize() reads the coordinator from the cluster environment).
"""

import os
import sys

import jax

from envs import platform
from mee_jax import watchdog
from mee_jax.data.cache import cache_dir
from mee_jax.training.config import parse_args
from mee_jax.training.loop import NonFiniteTrainingError, train


def main() -> None:
    config, args = parse_args()
    platform.configure(compilation_cache=cache_dir() / "xla")
    if args.distributed:
        jax.distributed.initialize()
    try:
        with watchdog.watch("training", f"{config.policy} on {config.suite}", timeout=args.stall_timeout):
            run_dir = train(config, args.workdir, resume=args.resume)
    except (ValueError, OSError, NonFiniteTrainingError) as error:  # bad input or a diverged run: one line
        if os.environ.get("MEE_JAX_TRACEBACK"):
            raise
        program = os.path.basename(sys.argv[0])  # train.py or mee-jax-train, as argparse names it
        sys.exit(f"{program}: error: {error}\n(set MEE_JAX_TRACEBACK=1 for the traceback)")
    print(f"run directory: {run_dir}")
    if config.eval_trials > 0:
        from mee_jax.evaluation.report import evaluate_run, format_table
        from mee_jax.evaluation.tensorboard import log_evaluation

        with watchdog.watch("evaluation", f"{run_dir} on {config.suite}", timeout=args.stall_timeout):
            results = evaluate_run(run_dir, suites=[config.suite], trials=config.eval_trials,
                                   physics=config.physics)
        print(format_table({f"{config.policy} + {config.objective.loss}": results}))
        log_evaluation(run_dir, results)


if __name__ == "__main__":
    main()
