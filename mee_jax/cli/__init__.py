"""The command-line entry points: ``train.py`` and ``eval.py`` at the top of the repository, and the console
scripts ``mee-jax-train`` and ``mee-jax-eval`` an install puts on the PATH, run these ``main`` functions."""
