"""Training: the config, the data-parallel train step, checkpoints, metrics, a run's policy (``run``) and the
loop (``train``)."""
