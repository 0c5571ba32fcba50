"""Train a policy with MSE + MEE on an MJX task suite, then evaluate it.

    python train.py                                   # the demo preset: CPU, minutes, prints a success table
    python train.py --preset paper-small --objective.loss tmee --objective.alpha 1.0 --workdir runs/spatial_tmee
    python train.py --workdir runs/spatial_tmee --preset paper-small --objective.loss tmee --objective.alpha 1.0 --resume

Every field of mee_jax.training.config.TrainConfig is a flag: --field-name value, --objective.field-name value
and --data.field-name value for the fields of its objective and data regime (--help lists them). Multi-host:
start one process per host with --distributed (jax.distributed.initialize() reads the coordinator from the
cluster environment).
"""

from mee_jax.cli.train import main

if __name__ == "__main__":
    main()
