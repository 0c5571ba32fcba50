"""``train(config, workdir)``: dataset → policy → data-parallel training with checkpoints and logs.

The loop is resumable to the bit: the batch stream is a pure function of the step (``BatchLoader.from_batch``),
the step key is ``fold_in(seed key, step)``, and the checkpoint holds the whole train state. A run killed at any
point (SIGKILL included) and restarted with ``--resume`` continues from its last checkpoint and reproduces the
losses an uninterrupted run logs from there on. SIGINT/SIGTERM save a checkpoint before exiting.

The step is one ``jax.jit`` program over a mesh of this process's devices (:mod:`mee_jax.training.sharding`):
the state replicated, each batch split along its windows, the metrics replicated scalars. The held-out
validation runs jitted on the same mesh.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import signal
import time

import jax
import numpy as np
import optax
import orbax.checkpoint as ocp
import tqdm

from envs import suite_cameras
from mee_jax import watchdog
from mee_jax.batch import CAMERA_KEYS
from mee_jax.data import cache, memory
from mee_jax.data.checks import check_dataset_matches, describe_dataset
from mee_jax.data.layout import resolve_layout
from mee_jax.data.loader import TrainingData, load_training_data, validation_batches
from mee_jax.models import Policy, make_policy
from mee_jax.training import checkpoint, sharding
from mee_jax.training.config import TrainConfig
from mee_jax.training.metrics import MetricsWriter, plot_curves
from mee_jax.training.run import policy_for
from mee_jax.training.step import (
    StepOptions,
    TrainState,
    deployed_params,
    init_state,
    make_sharded_train_step,
    optimizer_and_schedule,
)
from mee_jax.training.validation import Validator

CONFIG_FILE = "config.json"
# The final policy's action errors on the held-out windows, (N, D) float32 in normalised units.
HELD_OUT_ERRORS_FILE = "held_out_errors.npy"
# What the data regime did: its fields, the episodes kept, the demonstrations per task, the majority tasks.
REGIME_FILE = "data_regime.json"


def default_workdir(config: TrainConfig) -> pathlib.Path:
    """A new run directory under the cache, named by what it trains and when it started."""
    started = time.strftime("%Y%m%d-%H%M%S")
    return cache.cache_dir() / "runs" / f"{config.suite}_{config.policy}_{config.objective.loss}_seed{config.seed}_{started}"


def dataset_dir_for(config: TrainConfig) -> pathlib.Path:
    """The dataset a config trains on: ``config.dataset_dir``, or the cached expert dataset, built on first use."""
    if config.dataset_dir is not None:
        return pathlib.Path(config.dataset_dir)
    from mee_jax.data.build import BuildConfig, build_dataset
    from mee_jax.data.rlds import VERSION

    root = cache.cache_dir() / "datasets" / f"{config.demos_per_task}_demos"
    build = BuildConfig(suite=config.suite, demos_per_task=config.demos_per_task, image_size=config.image_size,
                        cameras="rgb" in config.observation, validation_fraction=config.validation_fraction,
                        physics=config.physics)
    if build.validation_fraction != 0.1:
        root = root.with_name(f"{root.name}_val{build.validation_fraction:g}")
    if (root / build.name / VERSION / "tokenizer.json").exists():
        return root / build.name / VERSION
    print(f"building the {build.name} dataset ({config.demos_per_task} expert demos per task, "
          f"{build.validation_demos} of them held out) under {root}")
    dataset_dir, counts = build_dataset(build, root)
    print(f"kept {counts.kept} successful episodes, dropped {counts.failed} failed ones")
    return dataset_dir


class NonFiniteTrainingError(FloatingPointError):
    """Training stopped because a step's loss or gradient norm was NaN or infinite."""


def _stop_if_not_finite(step: int, metrics: dict, checkpoints) -> None:
    """Raises :class:`NonFiniteTrainingError` naming ``step`` and its non-finite terms, if it had any.

    The train step leaves the state unchanged at such a step, and no checkpoint is written after it, so the
    run's last checkpoint is the last good state."""
    if bool(metrics["finite"]):
        return
    terms = {key: float(metrics[key]) for key in ("loss", "mse", "mee", "grad_norm") if key in metrics}
    bad = ", ".join(f"{key}={value}" for key, value in terms.items() if not math.isfinite(value))
    latest = checkpoints.latest_step()
    kept = f"the last good checkpoint is step {latest}" if latest is not None else "no checkpoint was written"
    raise NonFiniteTrainingError(
        f"training stopped at step {step}: non-finite {bad or 'loss'} ({kept}, in {checkpoints.directory}). "
        "Common causes: a learning rate too high for the batch, a very small --objective.sigma, or NaN in the "
        "dataset or its normalization.json."
    )


def _has_checkpoints(run_dir: pathlib.Path) -> bool:
    """Whether ``run_dir`` holds at least one saved checkpoint (an empty checkpoints/ left by a run that failed
    before its first save does not count)."""
    directory = run_dir / checkpoint.CHECKPOINT_DIR
    return directory.is_dir() and any(directory.iterdir())


def _make_run_dir(run_dir: pathlib.Path) -> bool:
    """Creates ``run_dir`` (and its parents) and checks it is writable; returns whether it was created."""
    created = not run_dir.exists()
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OSError(f"cannot create the run directory {run_dir}: {error.strerror or error}") from None
    if not os.access(run_dir, os.W_OK | os.X_OK):
        raise PermissionError(f"the run directory {run_dir} is not writable")
    return created


class _StopFlag:
    """The SIGINT/SIGTERM handler of the loop: it only records the signal, and the loop stops at the top of its
    next iteration. Raising from the handler would stop at an arbitrary bytecode: between a step's return and
    the assignment of its new state, the old state's buffers are already donated, and saving it would fail."""

    def __init__(self):
        self.signal_name: str | None = None

    def __call__(self, signum, frame) -> None:
        self.signal_name = signal.Signals(signum).name


def _check_training_resolution(store, config: TrainConfig, dataset_dir: pathlib.Path) -> None:
    """The images a run trains on must have the size it is evaluated at (``image_size``: the environment
    renders its cameras at that size), whatever the dataset declared."""
    for key in CAMERA_KEYS:
        shape = store.frame_shape(key)  # (H, W, 3), None: no such camera
        if shape is not None and shape[:2] != (config.image_size, config.image_size):
            raise ValueError(f"dataset {dataset_dir}: key 'observation/{key}' holds {shape[0]}x"
                             f"{shape[1]} images, but the run trains and evaluates at --image-size "
                             f"{config.image_size}")


def _prepare(config: TrainConfig):
    """Everything a run reads before it writes: its dataset (built on first use), the batches, the policy, the
    held-out validator, the number of steps and the device mesh."""
    layout = resolve_layout(config.dataset_layout)  # a bad layout file fails before a dataset is built
    dataset_dir = dataset_dir_for(config)
    check_dataset_matches(dataset_dir, suite=config.suite, image_size=config.image_size,
                          needs_cameras="rgb" in config.observation, layout=layout)
    # history and chunk: the preset's, or the run's action_chunk
    window = make_policy(config.policy, config.model_preset, **config.model_overrides()).config
    data = load_training_data(
        dataset_dir,
        batch_size=config.batch_size,
        history=window.history,
        chunk=window.chunk,
        seed=config.seed,
        regime=config.data,
        layout=layout,
        image_size=config.image_size,
        data_source=config.data_source,
        max_cached_episodes=config.data_cache_episodes,
    )
    _check_training_resolution(data.loader.store, config, dataset_dir)
    policy = policy_for(config, data.tokenizer, data.stats)
    mesh = sharding.data_mesh()
    if config.batch_size % mesh.size:
        raise ValueError(f"batch_size {config.batch_size} does not split over {mesh.size} devices")
    validator = None
    if data.validation is not None and config.validate_every > 0:
        validator = Validator(policy, validation_batches(data.validation, policy.history, policy.chunk,
                                                         min(config.batch_size, 256), config.validation_windows),
                              mesh=mesh)
    total_steps = config.steps or config.epochs * data.loader.batches_per_epoch
    return dataset_dir, data, policy, validator, total_steps, mesh


def _checked_run_dir(config: TrainConfig, workdir: str | pathlib.Path | None, resume: bool) -> pathlib.Path:
    """The run directory, after the checks that need no work: ``--resume`` of a run that exists with this very
    config, or a fresh run where no checkpoints are (a second run must not mix with the first)."""
    if workdir is None and resume:
        raise ValueError("--resume needs the --workdir of the run to continue")
    run_dir = pathlib.Path(workdir) if workdir is not None else default_workdir(config)
    config_path = run_dir / CONFIG_FILE
    if resume:
        if not config_path.exists():
            raise FileNotFoundError(f"--resume: {config_path} does not exist (nothing to resume)")
        saved = TrainConfig.load(config_path)
        if saved != config:
            changed = saved.differences(config)
            raise ValueError(f"--resume: {config_path} differs from the given config: {changed}")
    elif _has_checkpoints(run_dir):
        raise FileExistsError(f"{run_dir} already holds a run: pass --resume, or choose another --workdir")
    return run_dir


def _check_memory(config: TrainConfig) -> None:
    """Refuses, before anything is built or written, a run whose camera batches alone exceed the free memory."""
    history = make_policy(config.policy, config.model_preset, **config.model_overrides()).config.history
    cameras = len(suite_cameras(config.suite)) if "rgb" in config.observation else 0
    needed = memory.training_bytes(batch_size=config.batch_size, history=history, image_size=config.image_size,
                                   cameras=cameras)
    memory.check_fits(needed, f"training at image_size {config.image_size} (one batch of {config.batch_size} "
                              f"windows of {history} steps, {cameras} camera(s), float32)")


def _checkpoint_meta(config: TrainConfig, data, dataset_dir: pathlib.Path, total_steps: int) -> dict:
    """What every checkpoint carries besides the train state, so that a run restores without its dataset: the
    config, the normalisation statistics, the tokenizer, the data regime and where the dataset came from."""
    return {
        "config": config.to_dict(),
        "stats": data.stats.to_dict(),
        "tokenizer": data.tokenizer.to_dict(),
        "regime": data.regime_record,
        "dataset_dir": str(dataset_dir),
        "dataset": describe_dataset(dataset_dir),
        "total_steps": total_steps,
    }


@dataclasses.dataclass
class _Run:
    """A run once set up: what its loop reads (the data, the validator, the mesh, the keys) and where it writes
    (the run directory, the checkpoints). Not the train state: the loop donates it at every step."""

    config: TrainConfig
    run_dir: pathlib.Path
    data: TrainingData
    validator: Validator | None
    total_steps: int
    mesh: jax.sharding.Mesh
    optimizer: optax.GradientTransformation
    learning_rate: optax.Schedule
    policy: Policy
    base_key: jax.Array
    start_step: int
    checkpoints: ocp.CheckpointManager
    meta: dict
    resumed: bool


def _set_up(config: TrainConfig, workdir: str | pathlib.Path | None, resume: bool) -> tuple[_Run, TrainState]:
    """Checks, prepares and writes what a run needs before its first step: the run directory with its config and
    data regime; and the state it starts from, the initial one or with ``resume`` the last checkpoint's."""
    run_dir = _checked_run_dir(config, workdir, resume)
    _check_memory(config)
    created = _make_run_dir(run_dir)  # before any work, so that a path that cannot be written fails at once
    try:
        dataset_dir, data, policy, validator, total_steps, mesh = _prepare(config)
    except BaseException:
        if created and not any(run_dir.iterdir()):  # nothing written: leave no directory behind
            run_dir.rmdir()
        raise

    config.save(run_dir / CONFIG_FILE)
    (run_dir / REGIME_FILE).write_text(json.dumps(data.regime_record, indent=2) + "\n")
    optimizer, learning_rate = optimizer_and_schedule(config, total_steps)
    base_key = jax.random.key(config.seed)
    first_batch = next(data.loader.from_batch(0))
    state = init_state(policy, optimizer, base_key, {k: v[:1] for k, v in first_batch.items()},
                       ema=config.ema_decay > 0, base_scale=config.objective.match_gradient_scale)
    checkpoints = checkpoint.manager(run_dir, keep=config.keep_checkpoints)
    resumed = resume and checkpoints.latest_step() is not None
    if resumed:
        state, _ = checkpoint.restore(checkpoints, state)
    run = _Run(config=config, run_dir=run_dir, data=data, validator=validator, total_steps=total_steps, mesh=mesh,
               optimizer=optimizer, learning_rate=learning_rate, policy=policy, base_key=base_key,
               start_step=int(state.step), checkpoints=checkpoints,
               meta=_checkpoint_meta(config, data, dataset_dir, total_steps), resumed=resumed)
    return run, state


def write_summary(run_dir: pathlib.Path, total_steps: int, logged: dict) -> None:
    """The end of a finished run: summary.json (the step count and the last logged row) and curves.png."""
    (run_dir / "summary.json").write_text(json.dumps({"steps": total_steps, "final": logged}, indent=2) + "\n")
    try:  # the curves a user looks at first; a plotting failure must not fail a finished run
        plot_curves(run_dir, run_dir / "curves.png")
    except (ValueError, OSError, ImportError) as error:
        print(f"{run_dir}: curves.png not written: {error}")


def train(config: TrainConfig, workdir: str | pathlib.Path | None = None, resume: bool = False) -> pathlib.Path:
    """Trains ``config``'s policy; returns the run directory (config.json, checkpoints/, metrics.jsonl,
    summary.json and curves.png when finished, :data:`REGIME_FILE`, and :data:`HELD_OUT_ERRORS_FILE` when it
    validates)."""
    run, state = _set_up(config, workdir, resume)
    if run.resumed:
        if run.start_step >= run.total_steps:
            print(f"{run.run_dir} finished all {run.total_steps} steps already: nothing to resume")
            return run.run_dir
        print(f"resuming {run.run_dir} at step {run.start_step}")
    state = sharding.replicate(state, run.mesh)  # on the mesh before the first step, which donates it
    logged = _train_steps(run, state)
    write_summary(run.run_dir, run.total_steps, logged)
    return run.run_dir


def _train_steps(run: _Run, state: TrainState) -> dict:
    """Steps ``run`` from ``state`` (on the mesh, at the start step) to its last step, logging, validating and
    saving checkpoints on the way; returns the last logged row. SIGINT/SIGTERM save a checkpoint and exit
    with 130."""
    config, checkpoints, mesh, validator, total_steps = (run.config, run.checkpoints, run.mesh, run.validator,
                                                         run.total_steps)
    options = StepOptions.for_run(config, total_steps, run.learning_rate,
                                  coupling_tasks=tuple(run.data.regime_record.get("majority_tasks", ())))
    train_step = make_sharded_train_step(run.policy, run.optimizer, config.objective, options, mesh=mesh)
    writer = MetricsWriter(run.run_dir, resume_step=run.start_step)
    stream = run.data.loader.from_batch(run.start_step)
    stop = _StopFlag()
    previous_handlers = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    progress = tqdm.tqdm(total=total_steps, initial=run.start_step, desc="train", unit="step", dynamic_ncols=True)
    step, logged, held_out_shown = run.start_step, {}, "-"
    window_start, window_steps = time.perf_counter(), 0
    unchecked = None  # (step, metrics) of the last step, checked for non-finite numbers one step late
    try:
        while step < total_steps:
            if stop.signal_name is not None:
                progress.write(f"{stop.signal_name}: saving a checkpoint at step {step} before exiting")
                checkpoint.save(checkpoints, step, state, run.meta)
                raise SystemExit(130)
            batch = sharding.shard_batch(next(stream), mesh)
            step_key = sharding.replicate(jax.random.fold_in(run.base_key, step), mesh)
            state, metrics = train_step(state, batch, step_key)
            if unchecked is not None:  # the previous step has finished computing by now, or soon will
                _stop_if_not_finite(*unchecked, checkpoints)
            unchecked = (step, metrics)
            step += 1
            window_steps += 1
            progress.update(1)
            watchdog.beat(f"step {step}/{total_steps}")
            held_out = {}
            if validator is not None and (step % config.validate_every == 0 or step == total_steps):
                vectors = [] if step == total_steps else None
                held_out = validator(deployed_params(state), vectors)
                held_out_shown = f"{held_out['val_mse']:.4f}"
                if vectors:  # the final policy's held-out errors, for the study's error-distribution figure
                    np.save(run.run_dir / HELD_OUT_ERRORS_FILE, vectors[0].astype(np.float32))
            if step % config.log_every == 0 or step == total_steps:
                _stop_if_not_finite(*unchecked, checkpoints)
                logged = {key: float(value) for key, value in jax.device_get(metrics).items() if key != "finite"}
                elapsed = time.perf_counter() - window_start
                logged["examples_per_s"] = window_steps * config.batch_size / elapsed
                logged |= held_out
                writer.write(step - 1, logged)
                progress.set_postfix(loss=f"{logged['loss']:.4f}", mse=f"{logged['mse']:.4f}",
                                     val_mse=held_out_shown, ex_s=f"{logged['examples_per_s']:.0f}")
                window_start, window_steps = time.perf_counter(), 0
            elif held_out:
                writer.write(step - 1, held_out)
                logged |= held_out
            if step % config.checkpoint_every == 0 or step == total_steps:
                _stop_if_not_finite(*unchecked, checkpoints)
                checkpoint.save(checkpoints, step, state, run.meta)
    finally:
        progress.close()
        writer.close()
        for sig, handler in previous_handlers.items():
            signal.signal(sig, handler)
    return logged
