"""Success-rate evaluation of a trained run on the MJX suites, with 95% intervals, in the paper's table format.

The JSON report is that of ``envs.evaluate.evaluate_suites`` — ``{"suites": {suite: {"success_rate",
"ci95", "tasks": [{"instruction", "successes", "trials", "success_rate", "ci95"}]}}, "average"}`` — where
``ci95`` is the Wilson score interval [low, high] of the binomial success rate.
"""

from __future__ import annotations

import math
import pathlib
from typing import Any

import jax
import numpy as np

from mee_jax import watchdog
from mee_jax.evaluation.policy import CheckpointPolicy
from mee_jax.training.config import TrainConfig
from mee_jax.training.run import TrainedRun, load_run

SUITE_ORDER = ("spatial", "object", "goal", "long")
# The paper's Table 2 (SimplerEnv-WidowX): one column per task of the bridge suite, in task order.
BRIDGE_COLUMNS = ("Put Spoon", "Put Carrot", "Stack Cube", "Put Eggplant")
# The fields of a run's config that say how predicted chunks are executed (mee_jax.evaluation.execution).
EXECUTION_FIELDS = ("binarize_gripper", "replan_steps", "temporal_ensemble", "adaptive_ensemble", "adaptive_alpha")


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> list[float]:
    """The Wilson score interval of a binomial proportion (95% by default); [0, 1] for zero trials."""
    if trials == 0:
        return [0.0, 1.0]
    rate = successes / trials
    denominator = 1 + z**2 / trials
    center = (rate + z**2 / (2 * trials)) / denominator
    half = z * math.sqrt(rate * (1 - rate) / trials + z**2 / (4 * trials**2)) / denominator
    return [max(0.0, center - half), min(1.0, center + half)]


def add_intervals(report: dict) -> dict:
    """Adds ``ci95`` to every task and suite of an ``envs.evaluate`` report (in place; returns it)."""
    for suite in report["suites"].values():
        for task in suite["tasks"]:
            task["ci95"] = wilson_interval(task["successes"], task["trials"])
        successes = sum(task["successes"] for task in suite["tasks"])
        suite["ci95"] = wilson_interval(successes, sum(task["trials"] for task in suite["tasks"]))
    return report


def execution_settings(config: TrainConfig, overrides: dict | None = None) -> dict:
    """The chunk-execution settings of a run (its config's :data:`EXECUTION_FIELDS`), with those in
    ``overrides`` (a subset of them; None: none) replacing the config's."""
    overrides = overrides or {}
    unknown = sorted(set(overrides) - set(EXECUTION_FIELDS))
    if unknown:
        raise ValueError(f"unknown execution settings {unknown}; choose from {list(EXECUTION_FIELDS)}")
    return {name: overrides.get(name, getattr(config, name)) for name in EXECUTION_FIELDS}


def _suite_env_and_policy(run: TrainedRun, suite: str, image_noise: str | None,
                          render: bool | None = None,
                          execution: dict | None = None,
                          image_size: int | None = None) -> tuple[Any, CheckpointPolicy]:
    """The suite's environment at the run's image size, and the run's policy for that suite's instructions.

    ``render``: whether the environment renders its cameras (default: only if the policy looks at them; videos
    of a low-dim policy need them all the same). ``execution``: overrides of the run's chunk-execution
    settings (:func:`execution_settings`). ``image_size``: render at another size than the run's, which only a
    policy that does not look at the cameras allows (videos of a low-dim policy, for people to watch)."""
    import envs

    uses_cameras = run.policy.config.uses_cameras
    if image_noise is not None and not uses_cameras:
        raise ValueError(f"--image-noise {image_noise}: the run's policy observes {run.config.observation!r}, "
                         "no cameras to corrupt")
    if image_size is not None and uses_cameras and image_size != run.config.image_size:
        raise ValueError(f"--video-size {image_size}: the run's policy looks at {run.config.image_size}-px camera "
                         "images, so its videos are rendered at that size")
    render = uses_cameras if render is None else render
    env = envs.make(suite, image_size=run.config.image_size if image_size is None else image_size, render=render)
    expected = run.policy.config.object_state_dim
    if expected and expected != env.object_state_dim:
        raise ValueError(f"the run's policy reads an object state of size {expected} (its dataset's), but suite "
                         f"{suite!r} has one of size {env.object_state_dim}: it was trained on another suite")
    policy = CheckpointPolicy(
        run.policy, run.stats, run.tokenizer.encode(env.instructions), run.config.image_size, image_noise,
        **execution_settings(run.config, execution),
    )
    return env, policy


def evaluate_run(
    run_dir: str | pathlib.Path,
    *,
    suites: list[str],
    trials: int = 50,
    seed: int | None = None,
    image_noise: str | None = None,
    rng_seed: int = 0,
    execution: dict | None = None,
    step: int | None = None,
    params: str = "deployed",
    physics: str | None = None,
) -> dict:
    """Rolls out a run's checkpoint ``step`` (default: the latest) on ``suites`` × tasks × ``trials`` fixed
    initial states (at most a suite's fixed episodes per task: Bridge has 24).

    ``execution`` overrides the run's chunk-execution settings, e.g. ``{"replan_steps": 5}``
    (:func:`execution_settings`; None: the run's config). ``params``: which of the checkpoint's parameters
    (:data:`mee_jax.training.run.PARAMETER_CHOICES`; the report records it). ``physics``: the engine
    (`envs.physics`; default c on a CPU, mjx on an accelerator; each suite's report records it)."""
    from envs import evaluate
    from envs.core import EVALUATION_SEED

    run = load_run(run_dir, step, params=params)
    report = {}
    for name in suites:
        env, policy = _suite_env_and_policy(run, name, image_noise, execution=execution)
        initial_seed = EVALUATION_SEED if seed is None else seed
        suite_trials = evaluate.trials_per_task(env, trials, initial_seed)
        carry = policy.initial_carry(jax.device_put(run.params), env.num_tasks * suite_trials)
        report[name] = evaluate.evaluate_suite(env, policy, suite_trials, initial_seed, rng_seed,
                                               policy_carry=carry, physics=physics,
                                               on_progress=watchdog.show_progress)
    average = float(np.mean([suite["success_rate"] for suite in report.values()]))
    return add_intervals({"suites": report, "average": average, "checkpoint_step": run.step, "params": params})


def record_run_videos(
    run_dir: str | pathlib.Path,
    *,
    suites: list[str],
    videos: int,
    video_dir: str | pathlib.Path | None = None,
    seed: int | None = None,
    image_noise: str | None = None,
    rng_seed: int = 0,
    execution: dict | None = None,
    image_size: int | None = None,
    video_format: str = "gif",
    physics: str | None = None,
) -> list[pathlib.Path]:
    """Videos (``video_format``: ``"gif"`` or ``"mp4"``) of trial 0 of the first ``videos`` tasks of each suite,
    named ``{suite}_task{k}_{success|failure}.{video_format}``, under ``video_dir`` (default ``RUN_DIR/videos``);
    returns their paths. ``execution``: as in :func:`evaluate_run`. ``image_size``: camera pixels of the videos
    of a policy that does not observe the cameras (default: the run's image size). ``physics``: as in
    :func:`evaluate_run`."""
    from envs.core import EVALUATION_SEED
    from mee_jax.evaluation.videos import record_episodes, require_writer, write_video

    require_writer(video_format)

    run = load_run(run_dir)
    folder = pathlib.Path(video_dir) if video_dir is not None else pathlib.Path(run_dir) / "videos"
    paths = []
    for name in suites:
        env, policy = _suite_env_and_policy(run, name, image_noise, render=True, execution=execution,
                                            image_size=image_size)
        episodes = record_episodes(env, policy, jax.device_put(run.params), range(min(videos, env.num_tasks)),
                                   seed=EVALUATION_SEED if seed is None else seed, rng_seed=rng_seed,
                                   physics=physics)
        for task, (frames, success) in enumerate(episodes):
            outcome = "success" if success else "failure"
            paths.append(write_video(frames, folder / f"{name}_task{task:02d}_{outcome}.{video_format}"))
    return paths


def format_bridge_table(results: dict[str, dict]) -> str:
    """The paper's Table 2: one row per method (those with a ``bridge`` suite), the success rate (%) of each
    SimplerEnv-WidowX task with its Wilson 95% interval, and their average (a mean over the four tasks' rates,
    which have equal trials)."""
    rows = {label: report["suites"]["bridge"] for label, report in results.items() if "bridge" in report["suites"]}
    width = max(12, *(len(label) for label in rows))
    cell = 19
    header = f"{'Method':<{width}} " + " ".join(f"{c:>{cell}}" for c in BRIDGE_COLUMNS) + f" {'Avg':>{cell}}"
    lines = [header, "-" * len(header)]
    for label, suite in rows.items():
        cells = []
        for task in suite["tasks"]:
            low, high = task.get("ci95", wilson_interval(task["successes"], task["trials"]))
            cells.append(f"{100 * task['success_rate']:5.1f} [{100 * low:4.1f}–{100 * high:5.1f}]")
        low, high = suite.get("ci95", wilson_interval(0, 0))
        cells.append(f"{100 * suite['success_rate']:5.1f} [{100 * low:4.1f}–{100 * high:5.1f}]")
        lines.append(f"{label:<{width}} " + " ".join(f"{c:>{cell}}" for c in cells))
    return "\n".join(lines)


def format_table(results: dict[str, dict]) -> str:
    """The paper's table: one row per method, success rates (%) per suite and their average; for the bridge
    suite, also Table 2's per-task columns (`format_bridge_table`)."""
    present = [s for s in SUITE_ORDER if any(s in r["suites"] for r in results.values())]
    extra = sorted({s for r in results.values() for s in r["suites"]} - set(SUITE_ORDER))
    columns = present + extra
    width = max(12, *(len(label) for label in results))
    header = f"{'Method':<{width}} " + " ".join(f"{c.capitalize():>9}" for c in columns) + f" {'Avg':>9}"
    lines = [header, "-" * len(header)]
    for label, report in results.items():
        cells = [
            f"{100 * report['suites'][c]['success_rate']:>9.1f}" if c in report["suites"] else f"{'–':>9}"
            for c in columns
        ]
        lines.append(f"{label:<{width}} " + " ".join(cells) + f" {100 * report['average']:>9.1f}")
    for label, report in results.items():
        for name, suite in report["suites"].items():
            low, high = suite.get("ci95", wilson_interval(0, 0))
            lines.append(f"\n{label} — {name}: {100 * suite['success_rate']:.1f}% (95% CI {100 * low:.1f}–{100 * high:.1f})")
            for task_id, task in enumerate(suite["tasks"]):
                lines.append(
                    f"  {task_id:2d} {task['successes']:3d}/{task['trials']:<3d} {100 * task['success_rate']:5.1f}%  "
                    f"{task['instruction']}"
                )
    if any("bridge" in report["suites"] for report in results.values()):
        lines.append("\n" + format_bridge_table(results))
    return "\n".join(lines)
