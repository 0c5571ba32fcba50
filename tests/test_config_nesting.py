"""TrainConfig nests its objective (mee_jax.Objective) and its data regime (DataRegime): each of their fields is
declared once, where it is used, and keeps its flat name on the command line, in the study's tokens, in
``dataclasses.replace`` and in the flat config.json of runs written before the nesting."""

import dataclasses
import json

import pytest

from mee_jax.data.regimes import DataRegime
from mee_jax.losses import Objective
from mee_jax.study.spec import StudySpecError, base_config, parse_objectives, parse_regimes
from mee_jax.training.config import NESTED_FLAGS, PRESETS, TrainConfig, parse_args, parse_flag

# The demo preset's config.json as train.py wrote it before the nesting: every field at the top level.
FLAT_DEMO_CONFIG = """{"suite": "spatial", "demos_per_task": 100, "image_size": 32, "dataset_dir": null,
"few_shot_fraction": null, "imbalance_minority_demos": null, "imbalance_tasks": "random", "image_noise": null,
"action_noise": null, "action_noise_draw": "once", "data_seed": 0, "validation_fraction": 0.1,
"policy": "bc_transformer", "model_preset": "tiny", "observation": "low_dim", "action_chunk": null,
"denoiser_depth": null, "loss": "tmee", "alpha": 0.1, "sigma": 0.5, "sigma_w": 0.5,
"warmup_fraction": 0.3333333333333333, "granularity": "step", "adaptive_sigma_w": false, "batch_size": 64,
"epochs": 1, "steps": 10000, "learning_rate": 0.001, "b1": 0.9, "b2": 0.999, "weight_decay": 0.0001,
"grad_clip": 1.0, "augment_shift": 0, "color_jitter": 0.0, "lr_schedule": "constant", "warmup_steps": 0,
"binarize_gripper": true, "replan_steps": 2, "temporal_ensemble": 0.0, "seed": 0, "log_every": 100,
"validate_every": 1000, "validation_windows": 1024, "checkpoint_every": 2000, "keep_checkpoints": 3,
"eval_trials": 5}"""


def test_each_nested_field_has_one_home_and_one_flat_name():
    top_level = {field.name for field in dataclasses.fields(TrainConfig)}
    assert not top_level & set(NESTED_FLAGS)  # no field of Objective or DataRegime is declared again
    assert sorted(NESTED_FLAGS.values()) == sorted(
        [("objective", f.name) for f in dataclasses.fields(Objective)]
        + [("data", f.name) for f in dataclasses.fields(DataRegime)])
    assert NESTED_FLAGS["data_seed"] == ("data", "seed") and NESTED_FLAGS["sigma"] == ("objective", "sigma")
    assert isinstance(PRESETS["demo"].objective, Objective) and isinstance(PRESETS["demo"].data, DataRegime)


def test_a_flat_config_json_of_an_existing_run_loads(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(FLAT_DEMO_CONFIG)
    # A field missing from its file takes the class default (that run kept no parameter average), whatever
    # the preset says now.
    assert TrainConfig.load(path) == dataclasses.replace(PRESETS["demo"], ema_decay=0.0)
    # Fields added since that run take their defaults.
    added_since = {"imbalance_majority_demos": 40, "imbalance_majority_tasks": 5, "dataset_layout": "mee_jax",
                   "data_source": "memory", "data_cache_episodes": 32, "physics": None,
                   "ema_decay": PRESETS["demo"].ema_decay, "adaptive_ensemble": 0, "adaptive_alpha": 0.1,
                   "base_loss": "mse", "huber_delta": 1.0, "match_gradient_scale": False}
    assert PRESETS["demo"].flags() == json.loads(FLAT_DEMO_CONFIG) | added_since
    # What is written now is nested, and reads back.
    PRESETS["demo"].save(path)
    saved = json.loads(path.read_text())
    assert saved["objective"]["sigma"] == 0.5 and saved["data"]["seed"] == 0 and "sigma" not in saved
    assert TrainConfig.load(path) == PRESETS["demo"]
    with pytest.raises(ValueError, match=r"unknown objective config keys \['beta'\]"):
        TrainConfig.from_dict({**saved, "objective": {**saved["objective"], "beta": 1.0}})


def test_flat_names_construct_replace_and_read_the_nested_fields():
    config = dataclasses.replace(PRESETS["demo"], sigma=0.25, few_shot_fraction=0.2, data_seed=3)
    assert config.objective == dataclasses.replace(PRESETS["demo"].objective, sigma=0.25)
    assert config.data == DataRegime(few_shot_fraction=0.2, seed=3)
    assert (config.sigma, config.few_shot_fraction, config.data_seed) == (0.25, 0.2, 3)
    assert config.differences(PRESETS["demo"]) == {"few_shot_fraction": (0.2, None), "data_seed": (3, 0),
                                                   "sigma": (0.25, 0.5)}
    assert TrainConfig(loss="mse", alpha=0.0) == TrainConfig(objective=Objective(loss="mse", alpha=0.0))
    with pytest.raises(AttributeError, match="sigmaa"):
        _ = config.sigmaa
    with pytest.raises(TypeError, match="objective must be a Objective"):
        TrainConfig(objective={"loss": "mse"})


def test_the_flat_flags_and_study_tokens_set_the_nested_fields():
    config, _ = parse_args(["--sigma", "0.25", "--few-shot-fraction", "0.2", "--data-seed", "4",
                            "--imbalance-majority-demos", "30"])
    assert config.objective.sigma == 0.25 and config.data == DataRegime(few_shot_fraction=0.2, seed=4,
                                                                        imbalance_majority_demos=30)
    assert base_config("demo", ["sigma=0.25", "data-seed=4", "few_shot_fraction=0.2"]).flags() == config.flags() | {
        "imbalance_majority_demos": 40}
    assert parse_flag("adaptive_sigma_w", "yes") is True and parse_flag("few_shot_fraction", "none") is None
    with pytest.raises(ValueError, match="--granularity: 'episode' is not one of step, chunk, window"):
        parse_flag("granularity", "episode")
    with pytest.raises(StudySpecError, match="expected float, got 'big'"):
        parse_objectives(["tmee:sigma=big"])
    assert parse_regimes(["few_shot=0.2"])[0].overrides() == {"few_shot_fraction": 0.2}
