"""Evaluate a policy's task success rates on the MJX task suites.

    python eval.py --policy expert --suites spatial,object --trials 50 --out results.json
    python eval.py --checkpoint RUN_DIR --suites spatial --trials 50 --out results.json [--image-noise gaussian]
    python eval.py --checkpoint RUN_DIR --suites spatial --trials 5 --videos 3     # + GIFs of 3 episodes

Prints per-task and per-suite success and writes the JSON report (``envs.evaluate.evaluate_suites``'s schema,
with a Wilson 95% interval ``ci95`` per task and suite for checkpoints). ``--seed`` other than 0 draws initial
states other than the fixed evaluation set; ``--image-noise`` corrupts the policy's camera images (the paper's
zero-shot robustness test). ``--replan-steps``, ``--temporal-ensemble`` and ``--binarize-gripper`` override
how the checkpoint's predicted action chunks are executed (default: as its config says). A checkpoint's success
on the fixed states, executed as trained, also goes to its run's TensorBoard log at the checkpoint's step.
"""

from mee_jax.cli.evaluate import main

if __name__ == "__main__":
    main()
