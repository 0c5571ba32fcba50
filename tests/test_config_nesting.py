"""TrainConfig nests its objective (mee_jax.Objective) and its data regime (DataRegime): each of their fields is
declared once, where it is used, and is named by its dotted name (``objective.alpha``, ``data.seed``) on the
command line (``--objective.alpha``), in the study's ``--set`` keys and in ``TrainConfig.override``. The
config.json files of existing runs load: the nested layout written today and the flat one."""

import dataclasses
import json

import pytest

from mee_jax.data.regimes import DataRegime
from mee_jax.losses import Objective
from mee_jax.study.spec import StudySpecError, base_config, parse_objectives, parse_regimes
from mee_jax.training.config import (
    PRESETS,
    TrainConfig,
    build_parser,
    field_docs,
    field_names,
    paper_small,
    parse_args,
    parse_flag,
)

# The demo preset's config.json in the flat layout: every field at the top level, DataRegime.seed as data_seed.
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

# A config.json in the nested layout of TrainConfig.save: the demo preset with objective.sigma 0.25,
# data.few_shot_fraction 0.2, data.seed 3 and steps None.
NESTED_CONFIG = """{"suite": "spatial", "demos_per_task": 100, "image_size": 32, "dataset_dir": null,
"dataset_layout": "mee_jax", "data_source": "memory", "data_cache_episodes": 32, "data": {"few_shot_fraction": 0.2,
"imbalance_minority_demos": null, "imbalance_majority_demos": 40, "imbalance_majority_tasks": 5,
"imbalance_tasks": "random", "image_noise": null, "action_noise": null, "action_noise_draw": "once", "seed": 3},
"validation_fraction": 0.1, "policy": "bc_transformer", "model_preset": "tiny", "observation": "low_dim",
"action_chunk": null, "denoiser_depth": null, "objective": {"loss": "tmee", "alpha": 0.1, "sigma": 0.25,
"sigma_w": 0.5, "warmup_fraction": 0.3333333333333333, "granularity": "step", "adaptive_sigma_w": false,
"base_loss": "mse", "huber_delta": 1.0, "match_gradient_scale": false}, "batch_size": 64, "epochs": 1,
"steps": null, "learning_rate": 0.001, "b1": 0.9, "b2": 0.999, "weight_decay": 0.0001, "grad_clip": 1.0,
"ema_decay": 0.0, "augment_shift": 0, "color_jitter": 0.0, "lr_schedule": "constant", "warmup_steps": 0,
"binarize_gripper": true, "replan_steps": 2, "temporal_ensemble": 0.0, "adaptive_ensemble": 0,
"adaptive_alpha": 0.1, "seed": 0, "log_every": 100, "validate_every": 1000, "validation_windows": 1024,
"checkpoint_every": 2000, "keep_checkpoints": 3, "eval_trials": 5, "physics": null}"""

SIGMA_FEW_SHOT = {"objective.sigma": 0.25, "data.few_shot_fraction": 0.2, "data.seed": 3, "steps": None}


def test_each_nested_field_has_one_home_and_one_dotted_name():
    top_level = {field.name for field in dataclasses.fields(TrainConfig)}
    nested = [name for name in field_names() if "." in name]
    assert sorted(nested) == sorted([f"objective.{f.name}" for f in dataclasses.fields(Objective)]
                                    + [f"data.{f.name}" for f in dataclasses.fields(DataRegime)])
    assert not top_level & {name.split(".")[1] for name in nested} - {"seed"}  # declared once (seed: both)
    assert isinstance(PRESETS["demo"].objective, Objective) and isinstance(PRESETS["demo"].data, DataRegime)
    assert not hasattr(PRESETS["demo"], "sigma")  # no flat aliases


def test_every_field_has_a_docstring_for_its_help():
    for cls in (TrainConfig, Objective, DataRegime):
        docs = field_docs(cls)
        assert sorted(docs) == sorted(field.name for field in dataclasses.fields(cls)), cls
        assert all(len(text) > 10 for text in docs.values()), cls
    help_text = build_parser().format_help()
    for flag in ("--objective.alpha FLOAT", "--data.few-shot-fraction FLOAT|none", "--steps INT|none",
                 "--objective.loss {mse,tmee,cw_tmee,ew_tmee,variance}", "--binarize-gripper {true,false}",
                 "--population-seeds SEEDS", "--stall-timeout S", "The kernel bandwidth σ"):
        assert flag in help_text, flag


def test_override_takes_dotted_names_and_refuses_unknown_ones():
    config = PRESETS["demo"].override(SIGMA_FEW_SHOT)
    assert config.objective == dataclasses.replace(PRESETS["demo"].objective, sigma=0.25)
    assert config.data == DataRegime(few_shot_fraction=0.2, seed=3) and config.steps is None
    assert config.differences(PRESETS["demo"]) == {"data.few_shot_fraction": (0.2, None), "data.seed": (3, 0),
                                                   "objective.sigma": (0.25, 0.5), "steps": (None, 10000)}
    assert config.flat()["objective.sigma"] == 0.25 and list(config.flat()) == list(field_names())
    # Fields checked together change together; a whole nested config is applied before its fields.
    changed = TrainConfig().override({"objective.loss": "cw_tmee", "objective.adaptive_sigma_w": True})
    assert changed.objective == Objective(loss="cw_tmee", adaptive_sigma_w=True)
    assert TrainConfig().override({"objective": Objective(loss="mse"), "objective.alpha": 0.0}).objective == Objective(
        loss="mse", alpha=0.0)
    with pytest.raises(ValueError, match=r"unknown config field 'alpha'; did you mean objective.alpha\?"):
        PRESETS["demo"].override({"alpha": 0.5})
    with pytest.raises(ValueError, match=r"unknown config field 'objective.sigmaa'; did you mean objective.sigma"):
        PRESETS["demo"].override({"objective.sigmaa": 0.5})
    with pytest.raises(ValueError, match="objective: alpha must be finite"):
        PRESETS["demo"].override({"objective.alpha": -1.0})
    with pytest.raises(TypeError, match="objective must be a Objective"):
        TrainConfig(objective={"loss": "mse"})


def test_config_json_of_existing_runs_loads(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(NESTED_CONFIG)
    assert TrainConfig.load(path) == PRESETS["demo"].override(SIGMA_FEW_SHOT)
    path.write_text(FLAT_DEMO_CONFIG)
    # A field missing from its file takes the class default (that run kept no parameter average), whatever
    # the preset says now.
    assert TrainConfig.load(path) == dataclasses.replace(PRESETS["demo"], ema_decay=0.0)
    # What is written is nested, and reads back.
    PRESETS["demo"].save(path)
    saved = json.loads(path.read_text())
    assert saved["objective"]["sigma"] == 0.5 and saved["data"]["seed"] == 0 and "sigma" not in saved
    assert saved == json.loads(NESTED_CONFIG) | {"data": PRESETS["demo"].data.to_dict(), "steps": 10000,
                                                  "objective": dataclasses.asdict(PRESETS["demo"].objective)}
    assert TrainConfig.load(path) == PRESETS["demo"]
    with pytest.raises(ValueError, match=r"unknown config keys \['objective.beta'\]"):
        TrainConfig.from_dict({**saved, "objective": {**saved["objective"], "beta": 1.0}})


def test_nested_flags_set_the_nested_fields():
    config, _ = parse_args(["--objective.alpha", "1", "--data.few-shot-fraction", "0.2", "--data.seed", "4",
                            "--objective.sigma-w", "0.25", "--data.imbalance-majority-demos", "30", "--steps", "none"])
    assert config.objective == dataclasses.replace(PRESETS["demo"].objective, alpha=1.0, sigma_w=0.25)
    assert config.data == DataRegime(few_shot_fraction=0.2, seed=4, imbalance_majority_demos=30)
    assert config.steps is None
    assert parse_flag("objective.adaptive_sigma_w", "yes") is True
    assert parse_flag("data.few_shot_fraction", "none") is None
    with pytest.raises(ValueError, match="--objective.granularity: 'episode' is not one of step, chunk, window"):
        parse_flag("objective.granularity", "episode")


@pytest.mark.parametrize("argv, message", [
    (["--alpha", "1"], "unrecognized arguments: --alpha 1 (did you mean --objective.alpha?)"),
    (["--few-shot-fraction", "0.2"], "(did you mean --data.few-shot-fraction?)"),
    (["--objective.alpha", "big"], "argument --objective.alpha: expected float, got 'big'"),
    (["--data.image-noise", "blur"], "argument --data.image-noise: 'blur' is not one of motion_blur, "),
    (["--objective.alpha", "-1"], "objective: alpha must be finite and >= 0, got -1.0"),
])
def test_an_unknown_or_ill_typed_flag_fails_at_parsing_naming_it(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_args(argv)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]  # one line, after the usage
    assert message in error


def test_paper_small_gives_the_alpha_of_the_command_line():
    for suite in ("spatial", "object", "goal", "long"):
        for policy in ("bc_rnn", "bc_transformer", "bc_diffusion"):
            cli, _ = parse_args(["--preset", "paper-small", "--suite", suite, "--policy", policy])
            assert cli == paper_small(suite, policy), (suite, policy)
    assert paper_small("object").objective.alpha == 0.1 and paper_small("object", "bc_diffusion").objective.alpha == 0.01


def test_the_study_sets_dotted_fields_and_keeps_its_tokens():
    config, _ = parse_args(["--objective.sigma", "0.25", "--data.few-shot-fraction", "0.2", "--data.seed", "4"])
    assert base_config("demo", ["objective.sigma=0.25", "data.seed=4", "data.few-shot-fraction=0.2"]) == config
    assert base_config("paper-small", ["suite=object"]) == paper_small("object")
    with pytest.raises(StudySpecError, match="did you mean objective.sigma"):
        base_config("demo", ["sigma=1"])
    with pytest.raises(StudySpecError, match="expected float, got 'big'"):
        parse_objectives(["tmee:sigma=big"])
    assert parse_regimes(["few_shot=0.2"])[0].overrides() == {"few_shot_fraction": 0.2}
