"""Population training (mee_jax.training.population): members trained as one program against the same configs
trained alone, member run directories, a non-finite member, SIGKILL and resume."""

import dataclasses
import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from run_processes import finish, sigkill_once_exists

from mee_jax.data.loader import save_dataset_statistics
from mee_jax.data.rlds import write_dataset
from mee_jax.data.synthetic import SYNTHETIC_OBJECT_STATE_DIM, synthetic_episode
from mee_jax.losses import Objective, ObjectiveWeights
from mee_jax.training.config import PRESETS, TrainConfig
from mee_jax.training.loop import train
from mee_jax.training.metrics import read_metrics
from mee_jax.training.population import (
    STOPPED_FILE,
    member_weights,
    population_objective,
    train_population,
)
from mee_jax.training.run import load_run

REPO = pathlib.Path(__file__).resolve().parents[1]
LOGGED = ("loss", "mse", "mee", "mee_weight", "grad_norm", "error_entropy")


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    episodes = [synthetic_episode(seed, num_steps=12, image_size=0, task_id=seed % 3,
                                  split="validation" if seed >= 6 else "train") for seed in range(8)]
    directory = write_dataset(episodes, root=root, name="synthetic_lowdim", image_size=0,
                              object_state_dim=SYNTHETIC_OBJECT_STATE_DIM)
    save_dataset_statistics(directory, [episode for episode in episodes if episode.split == "train"])
    return directory


def tiny_config(dataset_dir, changes: dict | None = None, **fields) -> TrainConfig:
    """The tiny T-MEE config with ``changes`` (dotted names) and top-level ``fields``."""
    base = PRESETS["demo"].override({
        "dataset_dir": str(dataset_dir), "observation": "low_dim", "model_preset": "tiny", "image_size": 16,
        "batch_size": 8, "steps": 6, "log_every": 1, "validate_every": 0, "validation_windows": 16,
        "checkpoint_every": 3, "eval_trials": 0, "objective.warmup_fraction": 1 / 3, "objective.alpha": 0.5,
        "objective.loss": "tmee",
    })
    return base.override({**(changes or {}), **fields})


def members(dataset_dir) -> list[TrainConfig]:
    """A T-MEE member and an MSE member of another seed and σ: every kind of difference a member may have."""
    return [tiny_config(dataset_dir, seed=0), tiny_config(dataset_dir, {"objective.loss": "mse", "objective.sigma": 0.8}, seed=1)]


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_members_log_the_losses_of_their_configs_trained_alone(dataset_dir, tmp_path):
    """Every logged step of each member equals its config's trained alone; a third member whose gradient
    overflows at the switch step (α = 3e38) is stopped there without disturbing the others."""
    configs = members(dataset_dir)
    diverging = tiny_config(dataset_dir, {"objective.alpha": 3e38}, seed=2)
    population = train_population([*configs, diverging], [tmp_path / f"member{i}" for i in range(3)])
    stopped = json.loads((population[2] / STOPPED_FILE).read_text())
    assert stopped["step"] == 2 and stopped["last_checkpoint"] is None and "grad_norm" in stopped["non_finite"]
    assert [row["step"] for row in read_metrics(population[2] / "metrics.jsonl")] == [0, 1]
    assert not (population[2] / "summary.json").exists() and not (population[2] / "checkpoints" / "3").exists()
    for index, (config, member_dir) in enumerate(zip(configs, population)):
        alone = read_metrics(train(config, tmp_path / f"alone{index}") / "metrics.jsonl")
        together = read_metrics(member_dir / "metrics.jsonl")
        assert [row["step"] for row in together] == [row["step"] for row in alone] == list(range(6))
        for row_alone, row_together in zip(alone, together):
            for key in LOGGED:
                if key in row_alone:
                    np.testing.assert_allclose(row_together[key], row_alone[key], rtol=1e-5,
                                               err_msg=f"member {index} step {row_alone['step']} {key}")
        # The warm-up is a third of 6 steps: MEE from step 2 on for the T-MEE members, never for MSE.
        weights = [row["mee_weight"] for row in together]
        expected = [0.0] * 6 if config.objective.loss == "mse" else [0.0, 0.0] + [config.objective.alpha] * 4
        np.testing.assert_allclose(weights, expected, rtol=1e-7)
        # An ordinary run directory: its config, and a checkpoint evaluation restores.
        assert TrainConfig.load(member_dir / "config.json") == config
        assert json.loads((member_dir / "summary.json").read_text())["steps"] == 6
        # Its parameters are those trained alone within a step of the learning rate (Adam's normalisation turns
        # float differences of near-zero gradients into differences of up to one step), while another seed's
        # initialisation differs by far more.
        trained, trained_alone = load_run(member_dir), load_run(tmp_path / f"alone{index}")
        for leaf, leaf_alone in zip(jax.tree.leaves(trained.params), jax.tree.leaves(trained_alone.params)):
            np.testing.assert_allclose(leaf, leaf_alone, rtol=0, atol=config.learning_rate)


@pytest.mark.slow
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_gradient_scale_members_measure_their_own_ratio_as_alone(dataset_dir, tmp_path):
    """Members of the gradient-scale control (r·MSE after the switch, r measured on the member's own batch)
    log the base weight r and the losses of their configs trained alone."""
    configs = [tiny_config(dataset_dir, {"objective.match_gradient_scale": True}, seed=seed) for seed in (0, 1)]
    population = train_population(configs, [tmp_path / f"member{i}" for i in range(2)])
    ratios = []
    for index, (config, member_dir) in enumerate(zip(configs, population)):
        alone = read_metrics(train(config, tmp_path / f"alone{index}") / "metrics.jsonl")
        together = read_metrics(member_dir / "metrics.jsonl")
        for row_alone, row_together in zip(alone, together, strict=True):
            for key in (*LOGGED, "base_scale"):
                if key in row_alone:
                    np.testing.assert_allclose(row_together[key], row_alone[key], rtol=1e-5,
                                               err_msg=f"member {index} step {row_alone['step']} {key}")
        # 1 before the switch step (2), then the ratio measured there, held.
        scales = [row["base_scale"] for row in together]
        assert scales[:2] == [1.0, 1.0] and len(set(scales[2:])) == 1 and scales[2] != 1.0
        ratios.append(scales[2])
    assert ratios[0] != ratios[1]  # each member its own batch and parameters


def test_population_refuses_members_of_other_shapes_or_kinds(dataset_dir):
    base = tiny_config(dataset_dir)
    with pytest.raises(ValueError, match=r"member 1 differs from member 0 in batch_size \(8 vs 16\)"):
        population_objective([base, dataclasses.replace(base, batch_size=16)])
    with pytest.raises(ValueError, match="one MEE kind per population"):
        population_objective([base, base.override({"objective.loss": "ew_tmee"})])
    scaled = base.override({"objective.match_gradient_scale": True})
    with pytest.raises(ValueError, match="match_gradient_scale members"):
        population_objective([scaled, scaled.override({"seed": 1, "objective.alpha": 1.0})])
    with pytest.raises(ValueError, match="at least one member"):
        population_objective([])
    # MSE joins a T-MEE population; the objective run is T-MEE's.
    assert population_objective([base.override({"objective.loss": "mse"}), base]).loss == "tmee"


def test_member_weights_compile_shared_numbers_and_stack_varying_ones(dataset_dir):
    configs = members(dataset_dir)
    shared, varying = member_weights(configs, total_steps=6)
    assert shared == {"sigma_w": 0.5, "switch_step": 2}  # ceil(6 / 3)
    np.testing.assert_array_equal(varying["alpha"], np.float32([0.5, 0.0]))  # MSE: alpha 0
    np.testing.assert_array_equal(varying["sigma"], np.float32([0.5, 0.8]))


def _population_process(dataset_dir, workdir: pathlib.Path, resume: bool = False) -> subprocess.Popen:
    """``train.py --population-seeds 0,1`` on the tiny config, in a fresh process as a user would run it."""
    flags = ["--dataset-dir", str(dataset_dir), "--observation", "low_dim", "--model-preset", "tiny",
             "--image-size", "16", "--batch-size", "8", "--steps", "8", "--log-every", "1", "--validate-every", "4",
             "--validation-windows", "16", "--checkpoint-every", "2", "--keep-checkpoints", "2",
             "--eval-trials", "0", "--objective.alpha", "0.5"]
    command = [sys.executable, "train.py", "--population-seeds", "0,1", "--workdir", str(workdir), *flags]
    return subprocess.Popen(command + (["--resume"] if resume else []), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_sigkill_and_resume_reproduce_the_uninterrupted_population(dataset_dir, tmp_path):
    """A population SIGKILLed once its first member has saved step 4 (the other may not have: members save one
    after another) and resumed from the last step both saved and resumed logs what an uninterrupted population logs."""
    finish(_population_process(dataset_dir, tmp_path / "reference"), timeout=900)
    killed = tmp_path / "killed"
    sigkill_once_exists(_population_process(dataset_dir, killed), killed / "member00_seed0" / "checkpoints" / "4",
                        timeout=600, poll=0.01)
    assert not (killed / "member00_seed0" / "summary.json").exists(), "the run finished before it was killed"
    finish(_population_process(dataset_dir, killed, resume=True), timeout=900)
    for member in ("member00_seed0", "member01_seed1"):
        reference = read_metrics(tmp_path / "reference" / member / "metrics.jsonl")
        resumed = read_metrics(killed / member / "metrics.jsonl")
        assert [row["step"] for row in resumed] == [row["step"] for row in reference]
        for row, expected in zip(resumed, reference):
            for key in ("loss", "mse", "mee", "grad_norm", "val_mse"):
                assert row.get(key) == expected.get(key), (member, row["step"], key)
        assert (killed / member / "summary.json").exists()
    # A member directory is an ordinary run: it restores as one.
    assert load_run(killed / "member01_seed1").step == 8
    assert TrainConfig.load(killed / "member01_seed1" / "config.json").seed == 1


def _numpy_objective(errors: np.ndarray, alpha: float, sigma: float, started: bool) -> tuple[float, float]:
    """(total, MEE term) in float64: MSE over all entries + α·T-MEE over the per-step vectors once started."""
    flat = errors.reshape(-1, errors.shape[-1]).astype(np.float64)
    squared = np.square(flat[:, None, :] - flat[None, :, :]).sum(-1)
    tmee = -np.log(np.mean(np.exp(-squared / (2 * sigma**2))))
    mee = tmee if started and alpha > 0 else 0.0
    return float(np.mean(flat**2) + (alpha if started else 0.0) * mee), mee


def test_traced_weights_give_the_objective_of_those_numbers():
    """One jitted T-MEE objective with α, σ and the switch step as arrays: each member's numbers give its own
    loss (NumPy float64 reference), before and after its switch step, and α = 0 (an MSE member) logs no MEE."""
    errors = np.random.default_rng(0).normal(size=(4, 3, 7)).astype(np.float32)
    template = Objective(loss="tmee", alpha=0.1, sigma=0.5)
    objective = jax.jit(lambda weights, step: template(errors, None, step=step, total_steps=6, weights=weights))
    for alpha, sigma, switch, step in [(0.7, 0.3, 3, 5), (0.7, 0.3, 3, 1), (0.0, 0.8, 3, 5), (2.0, 1.5, 0, 0)]:
        weights = ObjectiveWeights(jnp.float32(alpha), jnp.float32(sigma), jnp.float32(0.5), jnp.int32(switch))
        total, terms = objective(weights, jnp.int32(step))
        expected_total, expected_mee = _numpy_objective(errors, alpha, sigma, started=step >= switch)
        np.testing.assert_allclose(total, expected_total, rtol=1e-5, err_msg=str((alpha, sigma, step)))
        np.testing.assert_allclose(terms["mee"], expected_mee, rtol=1e-5, err_msg=str((alpha, sigma, step)))
        assert float(terms["mee_weight"]) == pytest.approx(alpha if step >= switch else 0.0)
