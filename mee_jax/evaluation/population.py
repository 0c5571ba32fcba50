"""Evaluating a population: every member × task × trial in one batched rollout, one compiled policy for all.

The environments are laid out member-major (member m runs environments m·n … m·n + n − 1, n = tasks × trials,
each member on the same fixed initial states in the order ``envs.evaluate`` uses), and
:class:`PopulationPolicy` applies the members' shared :class:`~mee_jax.evaluation.policy.CheckpointPolicy`
``vmap``ped over the member axis, each member with its own parameters and observation history in the carry. It
is an ordinary ``init``/``step`` policy, so both physics engines (`envs.physics`) run a population as they run
one policy.

Each member gets the report ``eval.py`` writes for it alone (:func:`mee_jax.evaluation.report.evaluate_run`'s
JSON). Its actions are the ones it computes alone on the same states (``tests/test_evaluation_population.py``).
Under MuJoCo C physics every environment steps on its own ``MjData``: a member's physics is the one it has alone,
and only the JAX side's float32 rounding may differ with the batch's size (``tests/test_rollout_c.py``), which
contact chaos can amplify now and then. Under MJX the whole batch is one program, whose layout changes episodes
more often (docs/architecture.md: chaotic contact dynamics): equal in distribution, not episode by episode.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax import watchdog
from mee_jax.evaluation.policy import CheckpointPolicy
from mee_jax.evaluation.report import EXECUTION_FIELDS, _suite_env_and_policy, add_intervals
from mee_jax.training.run import TrainedRun, load_run


@dataclasses.dataclass(frozen=True, eq=False)
class PopulationPolicy:
    """``members`` copies of one :class:`CheckpointPolicy`, each driving its own block of the environments
    (member-major: a batch of ``members · n`` environments, member m's are rows m·n … m·n + n − 1)."""

    member: CheckpointPolicy
    members: int

    def initial_carry(self, params, envs_per_member: int) -> dict:
        """Each member's :meth:`CheckpointPolicy.initial_carry` stacked on a leading member axis; ``params``
        holds the members' parameters stacked the same way ((P, ...) leaves)."""
        return jax.vmap(lambda member_params: self.member.initial_carry(member_params, envs_per_member))(params)

    def init(self, num_envs: int) -> dict:
        raise TypeError("PopulationPolicy needs its members' parameters: pass initial_carry(params, n) to the "
                        "rollout")

    def step(self, carry: dict, state, rng: jax.Array) -> tuple[dict, jax.Array]:
        """One control step of every member on its environments; the same ``rng`` for every member, so that a
        member's draws (policy noise, image corruption) are those it makes alone."""
        # Explicit sizes: -1 cannot be inferred for a leaf with a zero-size axis (an unrendered camera).
        by_member = jax.tree.map(
            lambda leaf: leaf.reshape(self.members, leaf.shape[0] // self.members, *leaf.shape[1:]), state)
        carry, actions = jax.vmap(self.member.step, in_axes=(0, 0, None))(carry, by_member, rng)
        return carry, actions.reshape(-1, actions.shape[-1])


def _check_one_population(runs: Sequence[TrainedRun], run_dirs: Sequence[pathlib.Path]) -> None:
    """Refuses runs that cannot share a program: another policy architecture, dataset statistics, instruction
    vocabulary or chunk execution than the first run's."""
    first = runs[0]

    def identity(run: TrainedRun) -> dict:
        return {"policy": run.policy.config, "stats": json.dumps(run.stats.to_dict(), sort_keys=True),
                "tokenizer": json.dumps(run.tokenizer.to_dict(), sort_keys=True),
                "image_size": run.config.image_size,
                **{name: getattr(run.config, name) for name in EXECUTION_FIELDS}}

    reference = identity(first)
    for run, run_dir in zip(runs[1:], run_dirs[1:]):
        differing = sorted(key for key, value in identity(run).items() if value != reference[key])
        if differing:
            raise ValueError(f"{run_dir} cannot be evaluated in one population with {run_dirs[0]}: they differ "
                             f"in {', '.join(differing)}")


def member_reports(success: np.ndarray, members: int, num_tasks: int, trials: int,
                   instructions: Sequence[str]) -> list[dict]:
    """Per member, ``envs.evaluate.evaluate_suite``'s suite report of its block of the (members · tasks ·
    trials,) member-major, task-major successes."""
    successes = np.asarray(success).reshape(members, num_tasks, trials).sum(axis=2)
    return [{"success_rate": float(row.sum()) / (num_tasks * trials),
             "tasks": [{"instruction": instruction, "successes": int(s), "trials": trials,
                        "success_rate": float(s) / trials} for instruction, s in zip(instructions, row)]}
            for row in successes]


def evaluate_population(
    run_dirs: Sequence[str | pathlib.Path],
    *,
    suites: list[str],
    trials: int = 50,
    seed: int | None = None,
    image_noise: str | None = None,
    rng_seed: int = 0,
    params: str = "deployed",
    physics: str | None = None,
) -> list[dict]:
    """Each run's :func:`~mee_jax.evaluation.report.evaluate_run` report (latest checkpoints; same arguments),
    all runs rolled out together: one rollout per suite for the whole population, its policy one program.
    ``physics``: the engine (`envs.physics`; default c on a CPU, where the members' physics runs on MuJoCo C's
    threads, mjx on an accelerator, where it is part of the one compiled rollout)."""
    from envs import evaluate
    from envs import physics as physics_engines
    from envs.core import EVALUATION_SEED
    from envs.rollout import spread_over_devices

    run_dirs = [pathlib.Path(run_dir) for run_dir in run_dirs]
    if not run_dirs:
        raise ValueError("a population evaluation needs at least one run directory")
    runs = [load_run(run_dir, params=params) for run_dir in run_dirs]
    _check_one_population(runs, run_dirs)
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *(run.params for run in runs))
    physics = physics_engines.resolve(physics)
    rollout = physics_engines.rollout_function(physics)
    reports: list[dict] = [{"suites": {}} for _ in runs]
    for name in suites:
        env, member_policy = _suite_env_and_policy(runs[0], name, image_noise)
        policy = PopulationPolicy(member_policy, len(runs))
        states = evaluate.initial_state_batch(env, trials, EVALUATION_SEED if seed is None else seed, physics)
        states = jax.tree.map(lambda leaf: jnp.concatenate([leaf] * len(runs)), states)
        states = spread_over_devices(states) if physics == "mjx" else states  # C runs its own threads
        per_member = env.num_tasks * trials
        watchdog.show_progress(f"{name}: {len(runs)} members x {per_member} episodes, {physics} physics, starting")
        result = rollout(env, policy, states, env.max_steps, jax.random.PRNGKey(rng_seed),
                         policy_carry=policy.initial_carry(stacked, per_member))
        invalid = np.asarray(result.invalid_actions).reshape(len(runs), per_member) > 0
        for report, suite, member_invalid in zip(
                reports, member_reports(np.asarray(result.success), len(runs), env.num_tasks, trials,
                                        env.instructions), invalid):
            report["suites"][name] = {**suite, "physics": physics, "invalid_action_episodes": int(member_invalid.sum())}
    for report, run in zip(reports, runs):
        report["average"] = float(np.mean([suite["success_rate"] for suite in report["suites"].values()]))
        report.update(checkpoint_step=run.step, params=params)
        add_intervals(report)
    return reports
