"""Training: the config, the data-parallel train step, checkpoints, metrics and the loop (``train``)."""
