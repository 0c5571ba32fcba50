"""Success-rate evaluation of a policy over task suites: one compiled rollout per suite, vmapped over
tasks × trials, from the fixed evaluation initial states (or fresh ones from another seed).
"""

from __future__ import annotations

import operator
import sys
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import physics as physics_engines
from envs.core import EVALUATION_SEED, Env
from envs.rollout import spread_over_devices


def trials_per_task(env: Env, trials: int, seed: int = EVALUATION_SEED) -> int:
    """``trials``, or fewer where the suite has fewer fixed evaluation episodes per task (Bridge: 24) and
    ``seed`` is the evaluation seed."""
    if seed == EVALUATION_SEED and env.evaluation_episodes is not None:
        return min(trials, env.evaluation_episodes)
    return trials


def initial_state_batch(env: Env, trials: int, seed: int = EVALUATION_SEED, physics: str | None = None):
    """Every task's ``trials`` initial states, concatenated task-major: (num_tasks * trials, ...); ``physics``
    (`envs.physics`) runs the reset's forward pass."""
    per_task = [physics_engines.initial_states(env, task, trials, seed, physics) for task in range(env.num_tasks)]
    return jax.tree.map(lambda *parts: jnp.concatenate(parts), *per_task)


def evaluate_suite(env: Env, policy, trials: int = 50, seed: int = EVALUATION_SEED, rng_seed: int = 0,
                   policy_carry=None, tasks_per_batch: int | None = None, physics: str | None = None,
                   on_progress: Callable[[str], None] | None = None) -> dict:
    """{"success_rate", "physics", "tasks": [{"instruction", "successes", "trials", "success_rate"}],
    "invalid_action_episodes"} for one suite (the last: episodes in which the policy gave a non-finite action,
    which the environment executed as a no-op; a warning line says so when there are any).

    ``physics``: the engine (`envs.physics`: ``mjx`` or ``c``; default ``c`` on a CPU, ``mjx`` on an accelerator).

    ``policy_carry``: the policy's initial carry for all num_tasks × trials envs (default ``policy.init``).
    ``tasks_per_batch``: by default all tasks × trials run as one batch (what an accelerator wants); on a CPU,
    smaller batches (a divisor of the number of tasks) finish sooner, since a batch runs until its slowest
    episode is done. Requires ``policy_carry`` to be None.
    ``on_progress``: called with a line saying how far the suite got, before the first batch and after each one
    (default: the line goes to stderr); a watchdog takes it as the evaluation's progress.
    """
    tasks_per_batch = tasks_per_batch or env.num_tasks
    if env.num_tasks % tasks_per_batch or (policy_carry is not None and tasks_per_batch != env.num_tasks):
        raise ValueError("tasks_per_batch must divide the number of tasks, and policy_carry needs one batch")
    physics = physics_engines.resolve(physics)
    rollout = physics_engines.rollout_function(physics)
    everything = initial_state_batch(env, trials, seed, physics)
    batch = tasks_per_batch * trials
    parts = [slice(first, first + batch) for first in range(0, env.num_tasks * trials, batch)]
    began, done, invalid = time.perf_counter(), [], []
    show = on_progress or _print_progress
    show(f"{env.suite.name}: 0/{env.num_tasks * trials} episodes, starting")
    for part in parts:
        states = jax.tree.map(operator.itemgetter(part), everything)
        states = spread_over_devices(states) if physics == "mjx" else states  # C runs its own threads
        result = rollout(env, policy, states, env.max_steps, jax.random.PRNGKey(rng_seed), policy_carry=policy_carry)
        done.append(np.asarray(result.success))
        invalid.append(np.asarray(result.invalid_actions))
        show(_progress_line(env.suite.name, np.concatenate(done), env.num_tasks * trials,
                            time.perf_counter() - began))
    success = np.concatenate(done)
    successes = success.reshape(env.num_tasks, trials).sum(axis=1)
    tasks = [{"instruction": instruction, "successes": int(s), "trials": trials, "success_rate": float(s) / trials}
             for instruction, s in zip(env.instructions, successes)]
    invalid_episodes = int((np.concatenate(invalid) > 0).sum())
    if invalid_episodes:
        show(f"{env.suite.name}: warning: the policy gave a non-finite action (executed as a no-op) in "
             f"{invalid_episodes} of {success.size} episodes")
    return {"success_rate": float(successes.sum()) / (trials * env.num_tasks), "physics": physics, "tasks": tasks,
            "invalid_action_episodes": invalid_episodes}


def _progress_line(suite: str, success: np.ndarray, total: int, seconds: float) -> str:
    """How far a suite got, after a batch of episodes (a batch is one compiled rollout, so nothing finer)."""
    return f"{suite}: {success.size}/{total} episodes, {int(success.sum())} succeeded, {seconds:.0f} s"


def _print_progress(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def evaluate_suites(make_policy: Callable[[Env], object], suites: list[str], trials: int = 50,
                    seed: int = EVALUATION_SEED, image_size: int = 64, render: bool = True,
                    tasks_per_batch: int | None = None, physics: str | None = None,
                    on_progress: Callable[[str], None] | None = None) -> dict:
    """Evaluate ``make_policy(env)`` on each suite: {"suites": {name: evaluate_suite(...)}, "average": x}.

    ``render=False`` skips the cameras (for policies that read privileged state only, such as the expert);
    ``on_progress`` as in `evaluate_suite`.
    """
    report = {}
    for name in suites:
        env = envs.make(name, image_size=image_size, render=render)
        report[name] = evaluate_suite(env, make_policy(env), trials_per_task(env, trials, seed), seed,
                                      tasks_per_batch=tasks_per_batch, physics=physics, on_progress=on_progress)
    average = float(np.mean([suite["success_rate"] for suite in report.values()]))
    return {"suites": report, "average": average}


def format_report(report: dict) -> str:
    """A plain-text table of a report from `evaluate_suites`."""
    lines = []
    for name, suite in report["suites"].items():
        lines.append(f"== {name}: {suite['success_rate']:.1%}" + (f" ({suite['physics']} physics)"
                                                                 if "physics" in suite else ""))
        for task_id, task in enumerate(suite["tasks"]):
            lines.append(f"  {task_id:2d}  {task['successes']:3d}/{task['trials']:<3d} "
                         f"{task['success_rate']:6.1%}  {task['instruction']}")
    lines.append(f"== average: {report['average']:.1%}")
    return "\n".join(lines)
