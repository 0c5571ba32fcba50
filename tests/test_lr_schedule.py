"""The learning-rate schedule against its closed forms, the optimizer that applies it, and the config fields
of the recipe options (augmentation, schedule, chunk execution): validation, flags and config.json."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mee_jax.training.config import TrainConfig, parse_args
from mee_jax.training.step import learning_rate_schedule, make_optimizer, optimizer_for

PEAK = 1e-3


def config(**changes) -> TrainConfig:
    return dataclasses.replace(TrainConfig(), learning_rate=PEAK, weight_decay=0.0, **changes)


def values(schedule, steps) -> list[float]:
    return [float(schedule(step)) for step in steps]


def test_constant_without_and_with_warmup():
    assert values(learning_rate_schedule(config(), 100), [0, 50, 99]) == pytest.approx([PEAK] * 3)
    warm = learning_rate_schedule(config(warmup_steps=10), 100)
    assert values(warm, [0, 5, 10, 50, 100]) == pytest.approx([0.0, PEAK / 2, PEAK, PEAK, PEAK])


def test_cosine_matches_its_closed_form():
    schedule = learning_rate_schedule(config(lr_schedule="cosine", warmup_steps=10), 110)

    def cosine(step):  # after the warm-up: peak · (1 + cos(π (t - w) / (total - w))) / 2
        return PEAK * (1 + math.cos(math.pi * (step - 10) / 100)) / 2

    steps = [0, 5, 10, 35, 60, 85, 110]
    expected = [0.0, PEAK / 2, PEAK, cosine(35), PEAK / 2, cosine(85), 0.0]
    np.testing.assert_allclose(values(schedule, steps), expected, rtol=1e-5, atol=1e-9)
    no_warmup = learning_rate_schedule(config(lr_schedule="cosine"), 100)
    np.testing.assert_allclose(values(no_warmup, [0, 50, 100]), [PEAK, PEAK / 2, 0.0], rtol=1e-5, atol=1e-9)


def test_cosine_needs_steps_after_the_warmup():
    with pytest.raises(ValueError, match="warmup_steps 100"):
        learning_rate_schedule(config(lr_schedule="cosine", warmup_steps=100), 100)


def test_the_optimizer_applies_the_schedule():
    cfg = config(lr_schedule="cosine", warmup_steps=4)
    optimizer, schedule = optimizer_for(cfg, 20), learning_rate_schedule(cfg, 20)
    params = {"w": jnp.ones(3)}
    grads = {"w": jnp.full(3, 0.5)}
    opt_state = optimizer.init(params)
    for step in range(6):
        # A constant gradient: Adam's bias-corrected step is -lr · g / (|g| + eps) = -lr (no weight decay), up
        # to float32 rounding of 1 - b2.
        updates, opt_state = optimizer.update(grads, opt_state, params)
        np.testing.assert_allclose(updates["w"], -float(schedule(step)), rtol=1e-4, atol=1e-12)


def test_optimizer_state_structure_does_not_depend_on_the_horizon():
    params = {"w": jnp.ones(3)}
    for cfg in (config(lr_schedule="cosine", warmup_steps=5), config(warmup_steps=5)):
        structures = {jax.tree.structure(optimizer_for(cfg, total).init(params)) for total in (None, 6, 1000)}
        assert len(structures) == 1
    # A constant rate stays a number: the optimizer state of checkpoints from before schedules existed.
    before = make_optimizer(PEAK, b1=0.9, b2=0.999, weight_decay=0.0, grad_clip=0.0).init(params)
    assert jax.tree.structure(optimizer_for(config()).init(params)) == jax.tree.structure(before)


@pytest.mark.parametrize(
    "changes,message",
    [
        ({"augment_shift": -1}, "augment_shift must be an integer >= 0, got -1"),
        ({"color_jitter": -0.5}, r"color_jitter must be a finite number in \[0, inf\), got -0.5"),
        ({"warmup_steps": -3}, "warmup_steps must be an integer >= 0, got -3"),
        ({"temporal_ensemble": -0.1}, r"temporal_ensemble must be a finite number in \[0, inf\), got -0.1"),
        ({"lr_schedule": "linear"}, "lr_schedule must be one of .*'linear'"),
        ({"replan_steps": 0}, "replan_steps must be an integer >= 1, got 0"),
        ({"temporal_ensemble": 0.1, "replan_steps": 5}, "temporal_ensemble 0.1 needs replan_steps 1.*5"),
    ],
)
def test_config_validation_names_the_field_and_value(changes, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**changes)


def test_recipe_defaults_are_off():
    cfg = TrainConfig()
    assert (cfg.augment_shift, cfg.color_jitter, cfg.lr_schedule, cfg.warmup_steps) == (0, 0.0, "constant", 0)
    assert (cfg.binarize_gripper, cfg.replan_steps, cfg.temporal_ensemble) == (False, 1, 0.0)


@pytest.mark.parametrize("text,value", [("true", True), ("False", False), ("1", True), ("0", False),
                                        ("yes", True), ("NO", False)])
def test_bool_flags_parse_their_spelling(text, value):
    cfg, _ = parse_args(["--binarize-gripper", text])
    assert cfg.binarize_gripper is value


def test_a_bad_bool_flag_is_a_parser_error_naming_it(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--binarize-gripper", "maybe"])
    assert "--binarize-gripper" in capsys.readouterr().err


def test_recipe_flags_and_config_json_round_trip(tmp_path):
    cfg, _ = parse_args(["--observation", "rgb", "--augment-shift", "4", "--color-jitter", "0.2", "--lr-schedule", "cosine",
                         "--warmup-steps", "100", "--binarize-gripper", "true",
                         "--temporal-ensemble", "0.01", "--replan-steps", "1"])
    assert (cfg.augment_shift, cfg.color_jitter, cfg.lr_schedule, cfg.warmup_steps) == (4, 0.2, "cosine", 100)
    assert cfg.binarize_gripper is True and cfg.temporal_ensemble == 0.01
    cfg = dataclasses.replace(cfg, temporal_ensemble=0.0, replan_steps=3)
    cfg.save(tmp_path / "config.json")
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["binarize_gripper"] is True and saved["replan_steps"] == 3
    assert saved["lr_schedule"] == "cosine"
    assert TrainConfig.load(tmp_path / "config.json") == cfg


@pytest.mark.parametrize("argv, message", [
    (["--replan-steps", "100"],
     "replan_steps 100 exceeds the chunk length K=4 of policy 'bc_transformer' at model_preset 'tiny'"),
    (["--policy", "bc_diffusion", "--model-preset", "small", "--replan-steps", "9"],
     "replan_steps 9 exceeds the chunk length K=8 of policy 'bc_diffusion' at model_preset 'small'"),
    (["--observation", "low_dim", "--augment-shift", "4", "--color-jitter", "0.5"],
     "augment_shift 4, color_jitter 0.5: image option(s), but observation 'low_dim' has no camera images"),
    (["--observation", "low_dim", "--data.image-noise", "gaussian"],
     "data.image_noise 'gaussian': image option(s), but observation 'low_dim'"),
    (["--warmup-steps", "1000000", "--steps", "10"], "warmup_steps 1000000 must be < steps 10"),
    (["--seed", str(2**70)], f"seed must be an integer in [0, 2**32), got {2**70}"),
    (["--seed", "-1"], "seed must be an integer in [0, 2**32), got -1"),
])
def test_settings_that_cannot_work_are_refused_at_parse_time(argv, message, capsys):
    """Each of these trained (or failed after its run directory was made): the demo preset with one change.
    The refusal happens while the flags are parsed, before anything is built or written."""
    with pytest.raises(SystemExit) as exit_info:
        parse_args(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_image_options_are_accepted_with_images_and_the_chunk_bounds_replanning():
    config, _ = parse_args(["--observation", "rgb", "--augment-shift", "4", "--color-jitter", "0.5",
                            "--replan-steps", "4", "--warmup-steps", "9", "--steps", "10", "--seed", str(2**32 - 1)])
    assert (config.augment_shift, config.color_jitter, config.replan_steps, config.seed) == (4, 0.5, 4, 2**32 - 1)
    config, _ = parse_args(["--action-chunk", "100", "--replan-steps", "100"])
    assert config.replan_steps == 100
