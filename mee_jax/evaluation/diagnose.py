"""Why a trained policy fails: closed-loop episodes classified by what happened to the object it had to move.

    python -m mee_jax.evaluation.diagnose RUN_DIR [--suite spatial] [--trials 10] [--seed 1]

Rolls the run's policy out (its own execution settings, or the flags') and sorts every episode of the suite by
the first goal's subject object, read from the recorded object state (no camera needed):

* ``success``;
* ``never closed the gripper``;
* ``closed but never lifted`` (a missed grasp: the object never rose 5 cm);
* ``still holding at time-out`` (lifted and never put down: usually hovering near the target);
* ``released near the target, goal not met`` (within 6 cm of the target fixture);
* ``dropped or released elsewhere``.

Develop on ``--seed`` other than 0 (the fixed evaluation states); report on seed 0.
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np

LIFT_HEIGHT = 0.05  # metres above the object's initial height
NEAR_TARGET = 0.06  # metres, in the table plane

OUTCOMES = ("success", "never closed the gripper", "closed but never lifted", "still holding at time-out",
            "released near the target, goal not met", "dropped or released elsewhere")


def classify_episode(subject_position: np.ndarray, target_position: np.ndarray | None, gripper_action: np.ndarray,
                     success: bool) -> str:
    """One episode's outcome from its active steps: ``subject_position`` (T, 3) of the object to move,
    ``target_position`` (3,) of the fixture it goes to (None if it is not a fixture), ``gripper_action`` (T,)
    the executed gripper commands (> 0 closes)."""
    if success:
        return OUTCOMES[0]
    if not np.any(gripper_action > 0):
        return OUTCOMES[1]
    height = subject_position[:, 2] - subject_position[0, 2]
    if height.max() < LIFT_HEIGHT:
        return OUTCOMES[2]
    if height[-1] >= LIFT_HEIGHT:
        return OUTCOMES[3]
    if target_position is not None and np.linalg.norm(subject_position[-1, :2] - target_position[:2]) < NEAR_TARGET:
        return OUTCOMES[4]
    return OUTCOMES[5]


def _field_slices(layout: list[tuple[str, int]]) -> dict[str, slice]:
    slices, start = {}, 0
    for name, size in layout:
        slices[name] = slice(start, start + size)
        start += size
    return slices


def diagnose_run(run_dir: str, suite: str, trials: int, seed: int, execution: dict | None = None) -> dict:
    """{"outcomes": {outcome: count}, "tasks": [[outcome per trial] per task], "success_rate"}."""
    import jax

    from envs.evaluate import initial_state_batch
    from envs.rollout import rollout
    from mee_jax.evaluation.report import _suite_env_and_policy
    from mee_jax.training.run import load_run

    run = load_run(run_dir)
    env, policy = _suite_env_and_policy(run, suite, None, execution=execution)
    carry = policy.initial_carry(run.params, env.num_tasks * trials)
    result = rollout(env, policy, initial_state_batch(env, trials, seed), env.max_steps, jax.random.PRNGKey(0),
                     record=True, policy_carry=carry)
    trajectory = {key: np.asarray(value) for key, value in result.trajectory.items()}
    success, slices = np.asarray(result.success), _field_slices(env.object_state_layout)
    fixture_names = [f.name for f in env.suite.fixtures]
    outcomes = []
    for episode in range(env.num_tasks * trials):
        task = episode // trials
        goal = env.suite.tasks[task].goals[0]
        active = trajectory["active"][episode]
        objects = trajectory["object_state"][episode][active]
        subject = objects[:, slices[f"{goal.subject}/position"]] if f"{goal.subject}/position" in slices else None
        if subject is None:  # a joint goal: no object to follow
            outcomes.append(OUTCOMES[0] if success[episode] else "joint goal not met")
            continue
        target = (objects[0, slices[f"{goal.target}/position"]] if goal.target in fixture_names else None)
        outcomes.append(classify_episode(subject, target, trajectory["action"][episode][active][:, 6],
                                         bool(success[episode])))
    return {"outcomes": dict(collections.Counter(outcomes).most_common()),
            "tasks": [outcomes[t * trials:(t + 1) * trials] for t in range(env.num_tasks)],
            "success_rate": float(success.mean())}


def main() -> None:
    from mee_jax import platform

    platform.configure()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir")
    parser.add_argument("--suite", default="spatial")
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1, help="initial-state seed (0 = the fixed evaluation set)")
    parser.add_argument("--replan-steps", type=int, default=None)
    parser.add_argument("--out", help="JSON path")
    args = parser.parse_args()
    execution = {} if args.replan_steps is None else {"replan_steps": args.replan_steps}
    report = diagnose_run(args.run_dir, args.suite, args.trials, args.seed, execution)
    total = sum(report["outcomes"].values())
    print(f"{args.run_dir} on {args.suite}, {args.trials} trials per task, seed {args.seed}:")
    for outcome, count in report["outcomes"].items():
        print(f"  {count:4d}  {100 * count / total:5.1f}%  {outcome}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
