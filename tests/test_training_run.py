"""load_run: a run's checkpoint restored into the policy its config rebuilds, refused when the two disagree.

The runs are written directly (a low-dim tiny policy's initial parameters and the meta the loop writes), not
trained: what is tested is the restore, and initialising is seconds where training is a minute.
"""

import dataclasses
import pathlib

import jax
import numpy as np
import pytest

from mee_jax.data.stats import compute_stats
from mee_jax.data.tokenizer import InstructionTokenizer
from mee_jax.models import example_batch
from mee_jax.training import checkpoint
from mee_jax.training.config import PRESETS, TrainConfig
from mee_jax.training.run import load_run, policy_for
from mee_jax.training.step import init_state, optimizer_for

EMBEDDING = "['params']['observation']['language']['words']['embedding']"
_RNG = np.random.default_rng(0)
STATS = compute_stats([_RNG.normal(size=(6, 8))], [_RNG.uniform(-1, 1, (6, 7))], [_RNG.normal(size=(6, 5))])
CONFIG = dataclasses.replace(PRESETS["demo"], observation="low_dim", model_preset="tiny", eval_trials=0, ema_decay=0.0)
FEW_WORDS = InstructionTokenizer.from_texts(["put the bowl on the plate"])
MORE_WORDS = InstructionTokenizer.from_texts(["put the bowl on the plate", "open the top drawer of the cabinet"])


def _write_run(run_dir: pathlib.Path, *, trained: TrainConfig, trained_words: InstructionTokenizer,
               meta_config: TrainConfig, meta_words: InstructionTokenizer, seed: int = 0) -> dict:
    """Checkpoint 1 of a run whose parameters are those of ``trained``/``trained_words``'s policy but whose meta
    says ``meta_config``/``meta_words``; returns the saved parameters (host arrays)."""
    policy = policy_for(trained, trained_words, STATS)
    batch = jax.tree.map(lambda spec: np.zeros(spec.shape, spec.dtype), example_batch(policy.config))
    # Jitted, the init compiles once (and hits the persistent cache); eagerly it dispatches op by op, 2-3x slower.
    state = jax.jit(lambda key: init_state(policy, optimizer_for(trained), key, batch))(jax.random.key(seed))
    meta = {"config": meta_config.to_dict(), "stats": STATS.to_dict(), "tokenizer": meta_words.to_dict()}
    checkpoint.save(checkpoint.manager(run_dir), 1, state, meta)
    return jax.device_get(state.params)


def test_a_matching_checkpoint_restores_its_own_parameters(tmp_path):
    saved = _write_run(tmp_path / "run", trained=CONFIG, trained_words=FEW_WORDS, meta_config=CONFIG,
                       meta_words=FEW_WORDS, seed=3)
    run = load_run(tmp_path / "run")
    assert run.step == 1 and run.tokenizer.vocab_size == FEW_WORDS.vocab_size
    jax.tree.map(np.testing.assert_array_equal, run.params, saved)


def test_another_vocabulary_size_is_an_error_naming_the_run_parameter_and_shapes(tmp_path):
    few, more = FEW_WORDS.vocab_size, MORE_WORDS.vocab_size
    assert few < more
    _write_run(tmp_path / "run", trained=CONFIG, trained_words=MORE_WORDS, meta_config=CONFIG,
               meta_words=FEW_WORDS)
    with pytest.raises(ValueError) as error:
        load_run(tmp_path / "run")
    message = str(error.value)
    assert message.startswith(f"{tmp_path / 'run'} checkpoint 1: ")
    # Only the embedding's rows depend on the vocabulary: `more` words saved, `few` in the rebuilt policy.
    words = policy_for(CONFIG, FEW_WORDS, STATS).config.language_features
    assert f"parameter {EMBEDDING} is ({more}, {words}) in the checkpoint but ({few}, {words}) in the policy" \
        in message
    assert message.count("parameter [") == 1, message


def test_another_model_preset_is_an_error(tmp_path):
    small = dataclasses.replace(CONFIG, model_preset="small")
    _write_run(tmp_path / "run", trained=small, trained_words=FEW_WORDS, meta_config=CONFIG, meta_words=FEW_WORDS)
    with pytest.raises(ValueError, match=r"checkpoint 1: its parameters do not fit the policy its config builds") \
            as error:
        load_run(tmp_path / "run")
    assert "in the checkpoint but" in str(error.value) and "in the policy" in str(error.value)


def test_check_parameter_shapes_names_missing_extra_and_differing_paths():
    expected = {"['a']": (2, 3), "['b']": (4,), "['c']": ()}
    checkpoint.check_parameter_shapes(dict(expected), expected, "run")  # equal: no error
    saved = {"['a']": (3, 3), "['c']": (), "['d']": (5,)}
    with pytest.raises(ValueError) as error:
        checkpoint.check_parameter_shapes(saved, expected, "runs/x checkpoint 7")
    message = str(error.value)
    assert message.startswith("runs/x checkpoint 7: ")
    assert "parameter ['a'] is (3, 3) in the checkpoint but (2, 3) in the policy" in message
    assert "parameter ['b'] (4,) is missing from the checkpoint" in message
    assert "parameter ['d'] (5,) is in the checkpoint but not in the policy" in message
    with pytest.raises(ValueError, match=r"\(and 1 more\)$"):
        checkpoint.check_parameter_shapes(saved, expected, "run", shown=2)
