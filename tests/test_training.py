"""The train step, config, checkpoints and the resumable loop, on a synthetic dataset and a tiny policy."""

import dataclasses
import json
import math
import pathlib
import signal
import subprocess
import sys

import jax
import numpy as np
import optax
import pytest
from flax import jax_utils
from run_processes import finish, sigkill_once_exists
from tiny_steps import tiny_sgd_setup

from mee_jax.batch import synthetic_batch
from mee_jax.data.loader import save_dataset_statistics, split_for_devices
from mee_jax.data.rlds import write_dataset
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode
from mee_jax.evaluation.policy import load_run
from mee_jax.losses import Objective, error_samples
from mee_jax.models import example_batch, make_policy
from mee_jax.training import checkpoint
from mee_jax.training.config import FLAT_LAYOUT_NAMES, PRESETS, TrainConfig, demo, paper_small, parse_args
from mee_jax.training.loop import NonFiniteTrainingError, train
from mee_jax.training.metrics import plot_curves, read_metrics
from mee_jax.training.step import AXIS, StepOptions, init_state, make_train_step, optimizer_for, train_step_fn

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    episodes = [synthetic_episode(seed, num_steps=12, image_size=16, task_id=seed % 3) for seed in range(6)]
    directory = write_dataset(episodes, root=root, name="synthetic_16px", image_size=16, object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    save_dataset_statistics(directory, episodes)
    return directory


def tiny_config(dataset_dir, **changes) -> TrainConfig:
    base = dataclasses.replace(
        PRESETS["demo"],
        dataset_dir=str(dataset_dir),
        observation="rgb",
        model_preset="tiny",
        image_size=16,
        batch_size=8,
        steps=9,
        log_every=1,
        checkpoint_every=3,
        eval_trials=0,
    )
    return dataclasses.replace(base, **changes)


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_one_device_and_four_devices_take_the_same_step():
    policy, batch, optimizer, state = tiny_sgd_setup(batch_size=8)  # SGD: reassociation stays at 1e-7
    objective = Objective(loss="tmee", alpha=0.5, warmup_fraction=0.0)
    results = []
    for devices in (jax.local_devices()[:1], jax.local_devices()[:4]):
        step = make_train_step(policy, optimizer, objective, StepOptions(10, lambda s: 1e-3, entropy_every=1),
                               devices=devices)
        replicated = jax_utils.replicate(state, devices)
        key = jax_utils.replicate(jax.random.key(1), devices)
        for _ in range(2):
            replicated, metrics = step(replicated, split_for_devices(batch, len(devices)), key)
        results.append((jax.tree.map(lambda x: x[0], replicated.params), jax.device_get(metrics)))
    (params_1, metrics_1), (params_4, metrics_4) = results
    for key in ("loss", "mse", "mee", "grad_norm", "error_entropy"):
        np.testing.assert_allclose(metrics_4[key], np.full(4, metrics_1[key][0]), rtol=2e-5, err_msg=key)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), params_1, params_4)


def test_config_round_trip_and_flags(tmp_path):
    config, _ = parse_args(["--preset", "paper-small", "--objective.loss", "cw_tmee", "--objective.alpha", "1.0",
                            "--steps", "none"])
    assert config.objective.loss == "cw_tmee" and config.objective.alpha == 1.0 and config.steps is None
    assert config.learning_rate == 1e-4 and config.batch_size == 128 and config.epochs == 50
    path = tmp_path / "config.json"
    config.save(path)
    assert TrainConfig.load(path) == config
    assert parse_args([])[0] == PRESETS["demo"] == demo()
    with pytest.raises(ValueError, match="unknown config keys"):
        TrainConfig.from_dict({**config.to_dict(), "lr": 1.0})
    with pytest.raises(ValueError, match="loss must be"):
        TrainConfig().override({"objective.loss": "huber"})
    with pytest.raises(SystemExit):
        parse_args(["--batch-size", "many"])


@pytest.mark.parametrize("suite, alpha", [("spatial", 1.0), ("goal", 1.0), ("long", 1.0), ("object", 0.1)])
def test_paper_small_alpha_follows_the_suite(suite, alpha):
    config = parse_args(["--preset", "paper-small", "--suite", suite])[0]
    assert config == paper_small(suite) and config.objective.alpha == alpha  # the library's α is the CLI's
    explicit = ["--preset", "paper-small", "--suite", suite, "--objective.alpha", "0.01"]
    assert parse_args(explicit)[0].objective.alpha == 0.01  # an explicit --objective.alpha wins
    assert parse_args(["--suite", suite])[0].objective.alpha == PRESETS["demo"].objective.alpha  # others keep theirs


def test_paper_small_alpha_of_the_preset_and_of_bc_dp():
    assert parse_args(["--preset", "paper-small"])[0] == PRESETS["paper-small"] == paper_small()  # Spatial's α, 1.0
    # BC-DP's row of the appendix: 0.01 for spatial and object, 0.1 for goal and long.
    bc_dp = ["--preset", "paper-small", "--policy", "bc_diffusion"]
    suites = ("spatial", "object", "goal", "long")
    assert [parse_args([*bc_dp, "--suite", s])[0].objective.alpha for s in suites] == [0.01, 0.01, 0.1, 0.1]
    assert [paper_small(s, "bc_diffusion").objective.alpha for s in suites] == [0.01, 0.01, 0.1, 0.1]
    assert parse_args([*bc_dp, "--suite", "goal"])[0] == paper_small("goal", "bc_diffusion")
    # flow matching has no α in the appendix: the preset's.
    flow = ["--preset", "paper-small", "--policy", "flow_matching", "--suite", "object"]
    assert parse_args(flow)[0].objective.alpha == PRESETS["paper-small"].objective.alpha == 1.0
    # A policy without a paper-sized preset takes its own (the factory's model_preset).
    vla = parse_args(["--preset", "paper-small", "--policy", "vla_gr00t", "--model-preset", "tiny"])[0]
    assert vla == paper_small(policy="vla_gr00t", model_preset="tiny")


def test_protocol_options_flags_and_old_configs():
    config, _ = parse_args([
        "--objective.loss", "cw_tmee", "--objective.granularity", "window", "--objective.adaptive-sigma-w", "true",
        "--data.imbalance-minority-demos", "10", "--data.imbalance-tasks", "authors",
        "--data.action-noise", "impulse_element",
    ])
    assert config.objective == Objective(loss="cw_tmee", alpha=config.objective.alpha, granularity="window",
                                         adaptive_sigma_w=True)
    regime = config.data
    assert regime.imbalance_tasks == "authors" and regime.action_noise == "impulse_element"
    refused = (["--objective.granularity", "episode"], ["--data.imbalance-tasks", "first"],
               ["--data.action-noise", "impulses"], ["--objective.loss", "tmee", "--objective.adaptive-sigma-w", "true"],
               ["--data.imbalance-tasks", "authors"])
    for flags in refused:
        with pytest.raises(SystemExit) as exit_info:
            parse_args(flags)
        assert exit_info.value.code == 2, flags
    # A config.json written before these fields existed (flat) loads to today's behaviour, equal to the defaults.
    flat_names = {dotted: flat for flat, dotted in FLAT_LAYOUT_NAMES.items()}
    for preset in PRESETS.values():
        old = {flat_names.get(name, name): value for name, value in preset.flat().items()
               if name not in ("data.imbalance_tasks", "objective.adaptive_sigma_w")}
        assert TrainConfig.from_dict(json.loads(json.dumps(old))) == preset


def _per_device(x: jax.ShapeDtypeStruct) -> jax.ShapeDtypeStruct:
    """The abstract value with a leading device axis of 1, as a pmapped step takes it."""
    return jax.ShapeDtypeStruct((1, *x.shape), x.dtype)


# One policy in the fast tier; the other three compile a model each (about 10 s apiece on 2 cores).
@pytest.mark.parametrize("name", [pytest.param("bc_rnn", marks=pytest.mark.slow), "bc_transformer",
                                  pytest.param("bc_diffusion", marks=pytest.mark.slow),
                                  pytest.param("flow_matching", marks=pytest.mark.slow)])
def test_window_granularity_gives_one_sample_per_window_of_every_policy(name):
    """Every policy's errors have a window axis before K, so "window" makes N = B samples (R·B for the
    generative heads' R noise draws), each of T·K·D (P·K·D) entries. Shapes only: nothing is compiled."""
    policy = make_policy(name, "tiny")
    batch = example_batch(policy.config, batch_size=3)
    params = jax.eval_shape(policy.init, jax.random.key(0), batch)
    errors, mask = jax.eval_shape(lambda p, b: policy.errors(p, b, jax.random.key(0)), params, batch)

    def window_mee(e, m):
        return Objective(granularity="window").mee(e, m), *error_samples(e, m, granularity="window")

    value, samples, sample_mask = jax.eval_shape(window_mee, errors, mask)
    c = policy.config
    steps = c.head_steps if hasattr(c, "head_steps") else c.history
    leading = (c.repeats, 3) if hasattr(c, "repeats") else (3,)
    assert value.shape == () and sample_mask.shape == leading
    assert samples.shape == (*leading, steps * c.chunk * c.action_dim)
    # The train step (loss, gradient, entropy diagnostic) traces with it.
    objective = Objective(loss="cw_tmee", granularity="window", adaptive_sigma_w=True, warmup_fraction=0.0)
    optimizer = optax.adamw(1e-3)
    step = train_step_fn(policy, optimizer, objective, StepOptions(10, optax.constant_schedule(1e-3), 1))
    state = jax.eval_shape(lambda r, b: init_state(policy, optimizer, r, b), jax.random.key(0), batch)
    key = jax.eval_shape(lambda: jax.random.key(0))
    _, metrics = jax.eval_shape(jax.pmap(step, axis_name=AXIS), jax.tree.map(_per_device, state),
                                jax.tree.map(_per_device, batch), _per_device(key))
    assert metrics["mee"].shape == metrics["error_entropy"].shape == (1,)


@pytest.mark.slow
def test_run_writes_config_metrics_checkpoints_and_plot(dataset_dir, tmp_path):
    run_dir = train(tiny_config(dataset_dir), tmp_path / "run")
    assert TrainConfig.load(run_dir / "config.json") == tiny_config(dataset_dir)
    rows = read_metrics(run_dir / "metrics.jsonl")
    assert [row["step"] for row in rows] == list(range(9))
    for key in ("loss", "mse", "mee", "error_entropy", "grad_norm", "learning_rate", "examples_per_s"):
        assert all(np.isfinite(row[key]) for row in rows), key
    # The paper's schedule: MEE off for the first third of the 9 steps, on afterwards.
    assert [row["mee_weight"] for row in rows] == [0.0] * 3 + [pytest.approx(0.1)] * 6
    # Logging every 4th step: the error entropy is computed exactly at the logged steps (and the last).
    sparse = read_metrics(train(tiny_config(dataset_dir, log_every=4), tmp_path / "sparse") / "metrics.jsonl")
    assert [row["step"] for row in sparse] == [3, 7, 8]
    assert all(np.isfinite(row["error_entropy"]) for row in sparse)
    assert sorted(checkpoint.manager(run_dir).all_steps()) == [3, 6, 9]
    step, meta = checkpoint.restore_meta(run_dir)
    assert step == 9 and meta["config"] == tiny_config(dataset_dir).to_dict()
    assert set(meta["stats"]) >= {"state_mean", "state_std"} and meta["tokenizer"]
    assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))
    png = plot_curves(run_dir, tmp_path / "curves.png")
    assert png.stat().st_size > 10_000
    assert (run_dir / "curves.png").stat().st_size > 10_000  # written by train() itself at the end


@pytest.mark.slow
def test_a_run_reading_array_record_trains_on_the_batches_of_one_reading_memory(dataset_dir, tmp_path):
    config = tiny_config(dataset_dir, steps=3, checkpoint_every=3)
    memory = read_metrics(train(config, tmp_path / "memory") / "metrics.jsonl")
    on_disk = dataclasses.replace(config, data_source="array_record", data_cache_episodes=2)
    disk = read_metrics(train(on_disk, tmp_path / "disk") / "metrics.jsonl")
    assert [row["loss"] for row in disk] == [row["loss"] for row in memory]
    assert TrainConfig.load(tmp_path / "disk" / "config.json").data_source == "array_record"


@pytest.mark.parametrize("field, value", [
    ("learning_rate", float("nan")), ("learning_rate", 0.0), ("learning_rate", -1e-3),
    ("objective.sigma", float("nan")), ("objective.sigma_w", 0.0), ("objective.alpha", float("nan")),
    ("objective.alpha", -1.0), ("b1", 1.0), ("b2", -0.1),
    ("weight_decay", float("inf")), ("grad_clip", -1.0), ("color_jitter", float("nan")),
    ("validation_fraction", 1.0), ("steps", 0), ("steps", -5), ("demos_per_task", 0), ("batch_size", 0),
    ("image_size", 4), ("eval_trials", -1), ("suite", "kitchen"), ("policy", "bc_mlp"), ("model_preset", "huge"),
    ("observation", "depth"), ("objective.granularity", "nope"), ("objective.warmup_fraction", float("nan")),
    ("data.imbalance_tasks", "nope"), ("objective.adaptive_sigma_w", "maybe"), ("data_source", "disk"),
    ("data_cache_episodes", 0), ("physics", "bullet"),
])
def test_config_refuses_out_of_range_values(field, value):
    with pytest.raises(ValueError, match=field.rpartition(".")[2]):
        PRESETS["demo"].override({field: value})
    flag = "--" + field.replace("_", "-")
    with pytest.raises(SystemExit) as exit_info:  # the command line refuses it at parsing: exit code 2
        parse_args([flag, str(value)])
    assert exit_info.value.code == 2


@pytest.mark.slow
def test_refuses_to_overwrite_a_run(dataset_dir, tmp_path):
    # Nothing is written before the inputs are checked: a missing dataset leaves no run directory behind.
    with pytest.raises(FileNotFoundError):
        train(tiny_config(tmp_path / "no_dataset", steps=3), tmp_path / "run")
    assert not (tmp_path / "run").exists()
    # An empty checkpoints/ (a run that failed before its first save) does not block a new run.
    (tmp_path / "run" / checkpoint.CHECKPOINT_DIR).mkdir(parents=True)
    train(tiny_config(dataset_dir, steps=3), tmp_path / "run")
    with pytest.raises(FileExistsError, match="--resume"):
        train(tiny_config(dataset_dir, steps=3), tmp_path / "run")
    with pytest.raises(ValueError, match="differs"):
        train(tiny_config(dataset_dir, steps=4).override({"objective.alpha": 0.3}), tmp_path / "run", resume=True)
    # Resuming a finished run changes nothing (its summary keeps the final metrics).
    summary = (tmp_path / "run" / "summary.json").read_text()
    assert json.loads(summary)["final"]["loss"] > 0
    train(tiny_config(dataset_dir, steps=3), tmp_path / "run", resume=True)
    assert (tmp_path / "run" / "summary.json").read_text() == summary


def test_refuses_a_dataset_of_another_image_size_before_writing(dataset_dir, tmp_path):
    with pytest.raises(ValueError, match="has image_size 16, but the run asks for --image-size 32"):
        train(tiny_config(dataset_dir, image_size=32), tmp_path / "run")
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_training_stops_at_the_first_non_finite_loss(dataset_dir, tmp_path):
    # A learning rate of 1e38 makes the parameters huge after the first update and the loss infinite after.
    config = tiny_config(dataset_dir, steps=6, learning_rate=1e38, grad_clip=0.0, checkpoint_every=1)
    with pytest.raises(NonFiniteTrainingError, match=r"training stopped at step \d+: non-finite") as stop:
        train(config, tmp_path / "run")
    failed_step = int(stop.value.args[0].split("step ")[1].split(":")[0])
    saved = checkpoint.manager(tmp_path / "run").all_steps()
    assert saved and max(saved) <= failed_step < 6  # nothing saved after the failure
    assert f"last good checkpoint is step {max(saved)}" in stop.value.args[0]
    rows = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert all(np.isfinite(row["loss"]) for row in rows if row["step"] < failed_step)
    # Every checkpoint holds finite parameters, so the latest one evaluates.
    run = load_run(tmp_path / "run")
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(run.params))


@pytest.mark.slow
def test_evaluation_refuses_non_finite_parameters(dataset_dir, tmp_path):
    run_dir = train(tiny_config(dataset_dir, steps=3, ema_decay=0.999), tmp_path / "run")
    step, meta = checkpoint.restore_meta(run_dir)
    run = load_run(run_dir)  # with an average, it is what evaluation loads
    like = jax.eval_shape(lambda batch: init_state(run.policy, optimizer_for(run.config), jax.random.key(0), batch,
                                                   ema=True),
                          example_batch(run.policy.config))
    state, _ = checkpoint.restore(checkpoint.manager(run_dir), like)
    poison = jax.tree.map(lambda x: np.full_like(x, np.nan), state.params)
    checkpoint.save(checkpoint.manager(run_dir), step + 1, state.replace(ema_params=poison), meta)
    with pytest.raises(ValueError, match="non-finite values"):
        load_run(run_dir)
    load_run(run_dir, params="raw")  # the last step's parameters there are finite
    checkpoint.save(checkpoint.manager(run_dir), step + 2, state.replace(params=poison), meta)
    with pytest.raises(ValueError, match="non-finite values"):
        load_run(run_dir, params="raw")
    assert load_run(run_dir, step).step == step  # the earlier checkpoint still loads



def _training_process(config: TrainConfig, run_dir: pathlib.Path, resume: bool = False) -> subprocess.Popen:
    """``train(config, run_dir)`` in a fresh Python process (same environment as a user's command line)."""
    script = (
        "from mee_jax.training.config import TrainConfig; from mee_jax.training.loop import train; "
        f"train(TrainConfig.from_dict({config.to_dict()!r}), {str(run_dir)!r}, resume={resume})"
    )
    return subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_sigkill_and_resume_reproduce_the_uninterrupted_losses(dataset_dir, tmp_path):
    """A run SIGKILLed after a checkpoint and resumed logs the same losses as an uninterrupted one, bit for bit.

    All three runs are separate processes, as they would be for a user.
    """
    config = tiny_config(dataset_dir, steps=30, checkpoint_every=5)
    finish(_training_process(config, tmp_path / "reference"), timeout=600)
    reference = read_metrics(tmp_path / "reference" / "metrics.jsonl")

    run_dir = tmp_path / "killed"
    sigkill_once_exists(_training_process(config, run_dir), run_dir / "checkpoints" / "5", timeout=300, poll=0.02)
    resume_step = checkpoint.manager(run_dir).latest_step()
    assert resume_step is not None and resume_step < 30, "the run must be killed between checkpoints"

    finish(_training_process(config, run_dir, resume=True), timeout=600)
    resumed = read_metrics(run_dir / "metrics.jsonl")
    assert [row["step"] for row in resumed] == list(range(30))
    for before, after in zip(reference[resume_step:], resumed[resume_step:]):
        for key in ("loss", "mse", "mee", "grad_norm"):
            assert before[key] == after[key], (before["step"], key, before[key], after[key])


def test_train_cli_help_runs():
    out = subprocess.run(
        [sys.executable, "train.py", "--help"], cwd=REPO, capture_output=True, text=True, check=False
    )
    assert out.returncode == 0 and "--objective.loss" in out.stdout and "--resume" in out.stdout
    assert json.dumps(PRESETS["demo"].to_dict())


@pytest.mark.slow
def test_run_with_the_recipe_options_logs_its_schedule_and_restores(dataset_dir, tmp_path):
    config = tiny_config(dataset_dir, lr_schedule="cosine", warmup_steps=3, augment_shift=2, color_jitter=0.2)
    run_dir = train(config, tmp_path / "run")
    assert TrainConfig.load(run_dir / "config.json") == config
    rows = read_metrics(run_dir / "metrics.jsonl")
    assert all(np.isfinite(row["loss"]) for row in rows)
    # Linear warm-up over 3 of the 9 steps, then peak · (1 + cos(π (t - 3) / 6)) / 2, down to 0 at step 9.
    peak = config.learning_rate
    expected = [peak * t / 3 for t in range(3)] + [peak * (1 + math.cos(math.pi * (t - 3) / 6)) / 2
                                                   for t in range(3, 9)]
    np.testing.assert_allclose([row["learning_rate"] for row in rows], expected, rtol=1e-5, atol=1e-12)
    # Evaluation restores the checkpoint without knowing the run's length (the optimizer state's structure).
    assert load_run(run_dir).step == 9


@pytest.mark.slow  # compiles a pixel policy's train step with the per-group entropies
def test_train_step_logs_the_coupling_ratio_of_the_minority_to_the_majority_tasks():
    policy = make_policy("bc_transformer", "tiny", image_size=16)
    batch = synthetic_batch(0, batch_size=8, history=policy.history, chunk=policy.chunk, image_size=16)
    batch["task_id"] = np.array([0, 1, 2, 0, 1, 2, 0, 0], np.int32)  # majority tasks (0, 1): windows 0,1,3,4,6,7
    optimizer = optax.sgd(0.0)
    state = init_state(policy, optimizer, jax.random.key(0), batch)
    objective = Objective(loss="tmee", alpha=0.5, warmup_fraction=0.0)
    devices = jax.local_devices()[:1]
    options = StepOptions(10, lambda s: 0.0, entropy_every=1, coupling_tasks=(0, 1))
    step = make_train_step(policy, optimizer, objective, options, devices=devices)
    key = jax.random.key(1)
    _, metrics = step(jax_utils.replicate(state, devices), split_for_devices(batch, 1),
                      jax_utils.replicate(key, devices))
    # The same errors the step saw (device 0's key), split by hand into the two groups, in float64.
    errors, mask = policy.errors(state.params, batch, jax.random.fold_in(key, 0))
    errors, mask = np.asarray(errors, np.float64), np.asarray(mask)
    majority = np.isin(batch["task_id"], [0, 1])
    group_a = errors[mask & majority[:, None, None]]
    group_b = errors[mask & ~majority[:, None, None]]

    def mean_kernel(x, y):
        return np.exp(-((x[:, None] - y[None]) ** 2).sum(-1) / (2 * objective.sigma**2)).mean()

    expected = 2 * len(group_a) / len(group_b) * mean_kernel(group_a, group_b) / mean_kernel(group_b, group_b)
    np.testing.assert_allclose(float(metrics["coupling_ratio"][0]), expected, rtol=1e-4)


@pytest.mark.slow
def test_a_signal_between_a_step_and_its_assignment_saves_the_new_state(dataset_dir, tmp_path, monkeypatch):
    """SIGTERM arriving right after a step returned (its input state already donated) stops the run at the top of
    the next iteration with a checkpoint of the new state, and the resumed run logs the uninterrupted losses."""
    import os

    from mee_jax.training import loop

    config = tiny_config(dataset_dir, steps=8, checkpoint_every=100)
    train(config, tmp_path / "reference")
    reference = read_metrics(tmp_path / "reference" / "metrics.jsonl")

    make_step = loop.make_sharded_train_step

    def signalling_step_maker(*args, **kwargs):
        step_fn, calls = make_step(*args, **kwargs), []

        def step(state, batch, rng):
            new_state, metrics = step_fn(state, batch, rng)
            calls.append(1)
            if len(calls) == 4:
                os.kill(os.getpid(), signal.SIGTERM)  # delivered before this function returns
            return new_state, metrics
        return step

    monkeypatch.setattr(loop, "make_sharded_train_step", signalling_step_maker)
    run_dir = tmp_path / "signalled"
    with pytest.raises(SystemExit) as stopped:
        train(config, run_dir)
    assert stopped.value.code == 130
    assert checkpoint.manager(run_dir).latest_step() == 4
    monkeypatch.setattr(loop, "make_sharded_train_step", make_step)
    train(config, run_dir, resume=True)
    resumed = read_metrics(run_dir / "metrics.jsonl")
    assert [row["step"] for row in resumed] == list(range(8))
    for before, after in zip(reference[4:], resumed[4:]):
        for key in ("loss", "mse", "grad_norm"):
            assert before[key] == after[key], (before["step"], key)
