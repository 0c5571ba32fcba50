"""Evaluate a policy's task success rates on the MJX task suites: ``python eval.py --help``.

The body is :mod:`mee_jax.cli.evaluate` (also installed as ``mee-jax-eval``); its docstring has the examples.
"""

from mee_jax.cli.evaluate import main

if __name__ == "__main__":
    main()
