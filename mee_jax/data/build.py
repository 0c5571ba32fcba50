"""``python -m mee_jax.data.build``: generate a suite's demonstration dataset with the scripted experts.

For every task it draws ``demos_per_task * attempts_factor`` initial states, rolls the noisy scripted expert
out from them batch by batch (MJX or MuJoCo C physics, ``--physics``), and keeps the first ``demos_per_task`` successful episodes in
initial-state order (failures are dropped and counted). Optionally, no-op steps are dropped as in OpenVLA's
LIBERO regeneration. Episodes are written as an RLDS dataset (``rlds.py``) with the normalisation statistics
and tokenizer beside it. Every random draw derives from ``--seed``, so identical arguments give identical
files.

Use a ``--seed`` different from the one evaluation draws its initial states with, so that the evaluation
layouts are not training layouts.
"""

from __future__ import annotations

import argparse
import dataclasses
import operator
import pathlib
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import tqdm

from mee_jax import watchdog
from mee_jax.batch import CAMERA_KEYS
from mee_jax.data import memory
from mee_jax.data.cache import cache_dir
from mee_jax.data.loader import TOKENIZER_FILENAME, save_dataset_statistics
from mee_jax.data.rlds import VERSION, DatasetError, Episode, read_episodes, write_dataset
from mee_jax.data.stats import STATS_FILENAME

SPLIT_TRAIN, SPLIT_VALIDATION = "train", "validation"

NOOP_TRANSLATION_ROTATION_NORM = 1e-4


@dataclasses.dataclass(frozen=True)
class BuildConfig:
    suite: str
    demos_per_task: int
    image_size: int = 64
    seed: int = 1  # evaluation draws its initial states with envs.core.EVALUATION_SEED (0)
    expert_noise_scale: float = 0.0
    expert_timing_jitter: int = 0  # steps
    filter_noops: bool = False
    attempts_factor: float = 2.0  # initial states drawn per task, as a multiple of demos_per_task
    rollout_batch: int = 64
    cameras: bool = True  # the environment's cameras (envs.suite_cameras); False: a low-dimensional dataset
    # (object state, no images; the renderer never runs)
    validation_fraction: float = 0.1  # the last round(fraction * demos_per_task) demos of each task are held out
    physics: str | None = None  # envs.physics: "mjx" or "c"; None: c on a CPU, mjx on an accelerator

    def __post_init__(self):
        """Refuses counts and scales that cannot build a dataset, naming the field and the value (before any
        rollout, so nothing is written)."""
        at_least = {"demos_per_task": 1, "rollout_batch": 1, "expert_timing_jitter": 0, "seed": 0}
        if self.cameras:
            at_least["image_size"] = 1
        for name, low in at_least.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        # fewer initial states than demos could never give demos_per_task successes
        if not (np.isfinite(self.attempts_factor) and self.attempts_factor >= 1):
            raise ValueError(f"attempts_factor must be finite and >= 1, got {self.attempts_factor!r}")
        if not (np.isfinite(self.expert_noise_scale) and self.expert_noise_scale >= 0):
            raise ValueError(f"expert_noise_scale must be finite and >= 0, got {self.expert_noise_scale!r}")
        if not 0.0 <= self.validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must be in [0, 1), got {self.validation_fraction!r}")
        if self.physics is not None:
            from envs.physics import resolve  # envs (and JAX) only when an engine is named

            resolve(self.physics)

    @property
    def name(self) -> str:
        return f"{self.suite}_{self.image_size}px" if self.cameras else f"{self.suite}_lowdim"

    @property
    def validation_demos(self) -> int:
        """Demos per task held out from training (``split`` = "validation"): :meth:`held_out_of` of
        ``demos_per_task``."""
        return self.held_out_of(self.demos_per_task)

    def held_out_of(self, demos: int) -> int:
        """Of a task's ``demos``, those held out from training: at least 1 when the fraction is > 0 and the task
        has 2 demos or more."""
        if self.validation_fraction == 0 or demos < 2:
            return 0
        return min(demos - 1, max(1, round(self.validation_fraction * demos)))


def task_demos(suite: Any, task_id: int, demos_per_task: int) -> int:
    """The demonstrations of task ``task_id`` in a dataset of ``demos_per_task``: the suite's long-tailed share of
    them where it has one (`envs.suites.base.SuiteSpec.demo_shares`, Bridge), else all of them."""
    shares = getattr(suite, "demo_shares", None)
    return demos_per_task if shares is None else suite.demos_of_task(task_id, demos_per_task)


@dataclasses.dataclass
class BuildCounts:
    kept: int = 0
    failed: int = 0
    noop_steps_dropped: int = 0


def noop_steps(actions: np.ndarray) -> np.ndarray:
    """Bool ``(N,)``: steps whose translation and rotation are ~0 and whose gripper command repeats the
    previous step's (OpenVLA's LIBERO no-op rule; the first step's "previous" gripper command is its own)."""
    moving = np.linalg.norm(actions[:, :-1], axis=1) >= NOOP_TRANSLATION_ROTATION_NORM
    previous_gripper = np.concatenate([actions[:1, -1], actions[:-1, -1]])
    return ~moving & (actions[:, -1] == previous_gripper)


def _rollout_seed(seed: int, task_id: int, batch_index: int) -> int:
    """A distinct 63-bit seed per (build seed, task, rollout batch)."""
    return int(
        np.random.SeedSequence([seed, task_id, batch_index]).generate_state(1, np.uint64)[0] >> np.uint64(1)
    )


def _replay_state(initial_states: Any, index: int) -> tuple[np.ndarray, np.ndarray]:
    """qpos, qvel of state ``index`` of a batch (MJX ``Data`` under ``.data`` or ``.pipeline_state``)."""
    data = getattr(initial_states, "data", None) or getattr(initial_states, "pipeline_state", None)
    if data is None:
        raise TypeError(
            f"cannot find the MJX data (qpos, qvel) of initial states of type {type(initial_states)}"
        )
    return np.asarray(data.qpos[index], np.float64), np.asarray(data.qvel[index], np.float64)


def _task_episodes(
    env: Any,
    rollout: Callable,
    policy: Any,
    task_id: int,
    config: BuildConfig,
    counts: BuildCounts,
    progress: tqdm.tqdm,
) -> Iterator[Episode]:
    import jax  # only the generating side needs jax here

    from envs import physics as physics_engines
    from envs.core import Env
    from envs.rollout import spread_over_devices

    physics = physics_engines.resolve(config.physics)
    cameras = recorded_cameras(env, config)

    wanted = task_demos(getattr(env, "suite", None), task_id, config.demos_per_task)
    num_states = int(np.ceil(wanted * config.attempts_factor))
    # The experts rarely fail: roll out about as many episodes as are needed, then more only if some failed.
    batch_size = min(config.rollout_batch, wanted + wanted % 2)
    initial = (physics_engines.initial_states(env, task_id, num_states, config.seed, physics)
               if isinstance(env, Env) else env.initial_states(task_id, num_states, config.seed))
    instruction = env.instructions[task_id]
    kept = 0
    for batch_index, first in enumerate(range(0, num_states, batch_size)):
        indices = np.arange(first, min(first + batch_size, num_states))
        states = jax.tree.map(operator.itemgetter(indices), initial)
        states = spread_over_devices(states) if physics == "mjx" else states  # C runs its own threads
        rollout_seed = _rollout_seed(config.seed, task_id, batch_index)
        result = rollout(env, policy, states, env.max_steps, jax.random.key(rollout_seed), record=True)
        success, length = np.asarray(result.success), np.asarray(result.length)
        watchdog.beat(f"task {task_id}: rolled out {first + len(indices)}/{num_states} initial states")
        trajectory = {key: np.asarray(value) for key, value in result.trajectory.items()}
        for row, index in enumerate(indices):
            if not success[row]:
                counts.failed += 1
                progress.set_postfix(dropped=counts.failed)
                continue
            steps = np.arange(int(length[row]))
            actions = trajectory["action"][row, steps].astype(np.float32)
            if config.filter_noops:
                noop = noop_steps(actions)
                counts.noop_steps_dropped += int(noop.sum())
                steps = steps[~noop]
            qpos, qvel = _replay_state(initial, int(index))
            reward = np.zeros(len(steps), np.float32)
            reward[-1] = 1.0
            kept += 1
            counts.kept += 1
            progress.update()
            images = {key: trajectory[key][row, steps].astype(np.uint8) if key in cameras else None
                      for key in CAMERA_KEYS}
            yield Episode(
                **images,
                state=trajectory["state"][row, steps].astype(np.float32),
                object_state=trajectory["object_state"][row, steps].astype(np.float32),
                action=trajectory["action"][row, steps].astype(np.float32),
                reward=reward,
                instruction=instruction,
                task_id=task_id,
                metadata={
                    "episode_id": f"task{task_id:02d}_init{int(index):04d}",
                    "suite": config.suite,
                    "task_id": task_id,
                    "instruction": instruction,
                    "seed": config.seed,
                    "num_initial_states": num_states,
                    "initial_state_index": int(index),
                    "initial_qpos": qpos,
                    "initial_qvel": qvel,
                    "image_size": config.image_size if config.cameras else 0,
                    "split": SPLIT_TRAIN if kept <= wanted - config.held_out_of(wanted) else SPLIT_VALIDATION,
                    "rollout_seed": rollout_seed,
                    "expert_noise_scale": config.expert_noise_scale,
                    "expert_timing_jitter": config.expert_timing_jitter,
                    "kept_step_indices": steps.astype(np.int32),
                    "physics": physics,
                },
            )
            if kept == wanted:
                return
    raise DatasetError(
        f"dataset {config.name!r}: task {task_id} ({instruction!r}) gave {kept} successful episodes out of "
        f"{num_states} attempts, fewer than the {wanted} asked for; raise --attempts-factor"
    )


def recorded_cameras(env: Any, config: BuildConfig) -> tuple[str, ...]:
    """The observation keys of the cameras a build stores: those of ``env`` (its ``camera_names``: the agent
    view and the wrist view, or Bridge's one camera), none for a low-dimensional build."""
    return tuple(env.camera_names) if config.cameras else ()


def generate_episodes(
    env: Any, expert_policy: Callable, rollout: Callable, config: BuildConfig, counts: BuildCounts
) -> Iterator[Episode]:
    """Successful expert episodes of every task of ``env``, task by task (``counts`` is updated as they come).

    ``expert_policy(env, noise_scale, timing_jitter)`` and ``rollout(env, policy, initial_states, max_steps,
    rng, record=True)`` are ``envs.experts.expert_policy`` and ``envs.rollout.rollout``; the rollout result
    has ``success`` (B,), ``length`` (B,) and ``trajectory`` with the cameras of ``env.camera_names`` (``image``
    and ``wrist_image``, or ``image`` alone; (B, T, H, W, 3)), ``state`` (B, T, S) and ``action`` (B, T, D).
    """
    policy = expert_policy(env, config.expert_noise_scale, config.expert_timing_jitter)
    num_tasks = len(env.instructions)
    suite = getattr(env, "suite", None)
    with tqdm.tqdm(
        total=sum(task_demos(suite, task, config.demos_per_task) for task in range(num_tasks)),
        desc=f"{config.name} demos", unit="ep"
    ) as progress:
        for task_id in range(num_tasks):
            yield from _task_episodes(env, rollout, policy, task_id, config, counts, progress)


def build_dataset(
    config: BuildConfig,
    out: pathlib.Path,
    env: Any = None,
    expert_policy: Callable | None = None,
    rollout: Callable | None = None,
) -> tuple[pathlib.Path, BuildCounts]:
    """Generates, writes and summarises the dataset; returns its directory and the counts.

    ``env``, ``expert_policy`` and ``rollout`` default to the ``envs`` package's (tests pass stand-ins).

    A dataset directory that TFDS finalised but whose statistics were never written (the build was killed in
    between) is completed instead (``complete_dataset``); a complete one is not overwritten.
    """
    existing = pathlib.Path(out) / config.name / VERSION
    if existing.exists() and not is_complete(existing):
        return complete_dataset(config, existing)
    _remove_empty_incomplete_directories(pathlib.Path(out) / config.name)
    if env is None:
        from envs import suite_cameras, suite_spec  # the suite's sizes, without building its environment

        sizes = suite_spec(config.suite, training_tasks=True)
        cameras = suite_cameras(config.suite) if config.cameras else ()
    else:
        sizes, cameras = env, recorded_cameras(env, config)
    memory.check_fits(
        memory.build_bytes(num_tasks=len(sizes.instructions), demos_per_task=config.demos_per_task,
                           max_steps=sizes.max_steps, image_size=config.image_size, cameras=len(cameras),
                           rollout_batch=config.rollout_batch),
        f"building {config.name} ({config.demos_per_task} demos per task, one rollout batch of "
        f"{config.rollout_batch} recorded episodes)",
    )
    if env is None or expert_policy is None or rollout is None:
        import envs
        import envs.experts
        import envs.physics

        env = env if env is not None else envs.make(config.suite, image_size=config.image_size,
                                                     render=config.cameras, training_tasks=True)
        expert_policy = expert_policy or envs.experts.expert_policy
        rollout = rollout or envs.physics.rollout_function(config.physics)
    counts = BuildCounts()
    stored: list[Episode] = []

    def keep_light(episodes: Iterator[Episode]) -> Iterator[Episode]:
        """Passes episodes to the writer, keeping only what the statistics need (no images) in memory."""
        for episode in episodes:
            if episode.split == SPLIT_TRAIN:  # statistics come from the training demonstrations only
                stored.append(dataclasses.replace(episode, image=None, wrist_image=None))
            yield episode

    episodes = generate_episodes(env, expert_policy, rollout, config, counts)
    dataset_dir = write_dataset(
        keep_light(episodes), root=out, name=config.name, image_size=config.image_size if config.cameras else 0,
        object_state_dim=env.object_state_dim, cameras=recorded_cameras(env, config),
    )
    save_dataset_statistics(dataset_dir, stored)
    return dataset_dir, counts


def _remove_empty_incomplete_directories(name_dir: pathlib.Path) -> None:
    """Removes the empty ``incomplete.*`` directories that TFDS makes for a write and a killed build left
    behind (a non-empty one may be another build's, still writing, and is left alone)."""
    if name_dir.is_dir():
        for leftover in name_dir.glob("incomplete.*"):
            if leftover.is_dir() and not any(leftover.iterdir()):
                leftover.rmdir()


def is_complete(dataset_dir: pathlib.Path) -> bool:
    """Whether a built dataset has its statistics and tokenizer (written last, each atomically)."""
    return (dataset_dir / STATS_FILENAME).exists() and (dataset_dir / TOKENIZER_FILENAME).exists()


def complete_dataset(config: BuildConfig, dataset_dir: pathlib.Path) -> tuple[pathlib.Path, BuildCounts]:
    """Writes the missing ``normalization.json`` / ``tokenizer.json`` of a dataset whose build was killed after
    TFDS finalised it; returns its directory and the counts (failures are not recorded, so 0).

    The statistics come from its training episodes, so they equal those an uninterrupted build writes. The
    episodes must be those ``config`` builds (suite, image size, seed, expert noise, demos per task and held-out
    ones); otherwise it is a ``DatasetError`` naming the directory and the field, and nothing is written.
    """
    print(f"{dataset_dir}: the dataset lacks its statistics (an interrupted build?); completing it")
    episodes = read_episodes(dataset_dir)
    wanted = {
        "suite": config.suite,
        "image_size": config.image_size if config.cameras else 0,
        "seed": config.seed,
        "expert_noise_scale": np.float32(config.expert_noise_scale),
        "expert_timing_jitter": config.expert_timing_jitter,
    }
    for episode in episodes:
        for key, value in wanted.items():
            if episode.metadata.get(key) != value:
                raise DatasetError(
                    f"{dataset_dir} lacks its statistics and was built with {key} {episode.metadata.get(key)!r}, "
                    f"not {value!r}: remove that directory to rebuild it"
                )
    tasks = sorted({episode.task_id for episode in episodes})
    suite = _known_suite(config.suite)
    for task in tasks:
        splits = [episode.split for episode in episodes if episode.task_id == task]
        held_out, wanted = splits.count(SPLIT_VALIDATION), task_demos(suite, task, config.demos_per_task)
        if len(splits) != wanted or held_out != config.held_out_of(wanted):
            raise DatasetError(
                f"{dataset_dir} lacks its statistics and holds {len(splits)} demos of task {task} "
                f"({held_out} held out), not {wanted} ({config.held_out_of(wanted)} held out): remove "
                "that directory to rebuild it"
            )
    training = [dataclasses.replace(episode, image=None, wrist_image=None)
                for episode in episodes if episode.split == SPLIT_TRAIN]
    save_dataset_statistics(dataset_dir, training)
    return dataset_dir, BuildCounts(kept=len(episodes))


def _known_suite(name: str) -> Any:
    """The datasets' definition of suite ``name`` (`envs.suite_spec`), None for a name it does not know (a test's
    stand-in suite)."""
    import envs

    return envs.suite_spec(name, training_tasks=True) if name in envs.SUITES else None


def _directory_size(path: pathlib.Path) -> int:
    return sum(file.stat().st_size for file in path.rglob("*") if file.is_file())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", required=True, help="task suite: spatial, object, goal, long or bridge")
    parser.add_argument("--demos-per-task", type=int, default=50)
    parser.add_argument(
        "--out", type=pathlib.Path, default=cache_dir() / "datasets", help="dataset root directory"
    )
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=1, help="must differ from envs.core.EVALUATION_SEED")
    parser.add_argument("--expert-noise-scale", type=float, default=0.0)
    parser.add_argument("--expert-timing-jitter", type=int, default=0, help="in control steps")
    parser.add_argument(
        "--filter-noops", action="store_true", help="drop no-op steps (OpenVLA's LIBERO rule)"
    )
    parser.add_argument("--attempts-factor", type=float, default=2.0, help="initial states per task / demos")
    parser.add_argument("--rollout-batch", type=int, default=64, help="episodes rolled out at once")
    parser.add_argument("--low-dim", action="store_true", help="no cameras: object state only (much cheaper)")
    parser.add_argument("--physics", default=None,
                        help="physics engine, mjx or c (default: c on a CPU, mjx on an accelerator)")
    parser.add_argument("--validation-fraction", type=float, default=0.1,
                        help="fraction of each task's demos held out from training (episode_metadata/split)")
    watchdog.add_timeout_flag(parser)
    args = parser.parse_args(argv)
    from envs import SUITES
    from mee_jax import platform

    try:
        config = BuildConfig(
            suite=args.suite,
            demos_per_task=args.demos_per_task,
            image_size=args.image_size,
            seed=args.seed,
            expert_noise_scale=args.expert_noise_scale,
            expert_timing_jitter=args.expert_timing_jitter,
            filter_noops=args.filter_noops,
            attempts_factor=args.attempts_factor,
            rollout_batch=args.rollout_batch,
            cameras=not args.low_dim,
            validation_fraction=args.validation_fraction,
            physics=args.physics,
        )
    except ValueError as error:  # a value out of range: one line naming its flag and value, before anything runs
        field, _, rest = str(error).partition(" ")
        parser.error(f"--{field.replace('_', '-')} {rest}")
    if args.suite not in SUITES:
        parser.error(f"--suite must be one of {tuple(SUITES)}, got {args.suite!r}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} is a file: it must be the directory that holds the datasets")
    platform.configure(compilation_cache=cache_dir() / "xla")
    began = time.perf_counter()
    try:
        with watchdog.watch("dataset building", f"suite {config.suite}", timeout=args.stall_timeout):
            dataset_dir, counts = build_dataset(config, args.out)
    except (DatasetError, OSError, memory.InsufficientMemoryError) as error:  # one line each
        parser.exit(1, f"{parser.prog}: error: {error}\n")
    print(
        f"{dataset_dir}: kept {counts.kept} successful episodes, dropped {counts.failed} failed ones"
        + (f" and {counts.noop_steps_dropped} no-op steps" if config.filter_noops else "")
        + f"; {_directory_size(dataset_dir) / 2**20:.1f} MiB in {time.perf_counter() - began:.0f} s"
    )


if __name__ == "__main__":
    main()
