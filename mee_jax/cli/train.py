"""Train a policy with MSE + MEE on an MJX task suite, then evaluate it.

    python train.py                                   # the demo preset: CPU, minutes, prints a success table
    python train.py --preset paper-small --objective.loss tmee --objective.alpha 1.0 --workdir runs/spatial_tmee
    python train.py --workdir runs/spatial_tmee --preset paper-small --objective.loss tmee --objective.alpha 1.0 --resume
    python train.py --population-seeds 0-15 --workdir runs/demo16   # 16 seeds as one program, then evaluated

Every field of mee_jax.training.config.TrainConfig is a flag: --field-name value, --objective.field-name value
and --data.field-name value for the fields of its objective and data regime (--help lists them). Multi-host:
start one process per host with --distributed (jax.distributed.initialize() reads the coordinator from the
cluster environment).
"""

import os
import sys

import jax

from mee_jax import platform, watchdog
from mee_jax.data.cache import cache_dir
from mee_jax.training.config import parse_args
from mee_jax.training.loop import NonFiniteTrainingError, train


def main() -> None:
    config, args = parse_args()
    platform.configure(compilation_cache=cache_dir() / "xla")
    if args.distributed:
        jax.distributed.initialize()
    try:
        if args.population_seeds is not None:
            with watchdog.watch("population training", f"{config.policy} on {config.suite}",
                                timeout=args.stall_timeout):
                _train_population(config, args)
            return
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


def _train_population(config, args) -> None:
    """``--population-seeds``: the config once per seed, trained as one population, then evaluated as one
    (each member's success rates logged to its run's TensorBoard and metrics.jsonl, as for a single run)."""
    import dataclasses

    from mee_jax.training.population import default_member_dirs, train_population

    configs = [dataclasses.replace(config, seed=seed) for seed in args.population_seeds]
    workdirs = None if args.workdir is None else default_member_dirs(configs, args.workdir)
    run_dirs = train_population(configs, workdirs, resume=args.resume)
    print("member run directories:\n  " + "\n  ".join(str(run_dir) for run_dir in run_dirs))
    if config.eval_trials > 0:
        from mee_jax.evaluation.population import evaluate_population
        from mee_jax.evaluation.report import format_table
        from mee_jax.evaluation.tensorboard import log_evaluation

        reports = evaluate_population(run_dirs, suites=[config.suite], trials=config.eval_trials)
        for run_dir, report in zip(run_dirs, reports):
            log_evaluation(run_dir, report)
        print(format_table({f"{config.policy} + {c.objective.loss}, seed {c.seed}": r
                            for c, r in zip(configs, reports)}))


if __name__ == "__main__":
    main()
