"""The parameter average of ``--ema-decay``: a float64 NumPy recurrence as the reference, training unchanged by it,
and checkpoints with and without it (those written before it existed included) restoring as they should."""

import dataclasses

import flax
import jax
import numpy as np
import optax
import pytest

from mee_jax.data.stats import compute_stats
from mee_jax.data.tokenizer import InstructionTokenizer
from mee_jax.losses import Objective
from mee_jax.models import example_batch
from mee_jax.training import checkpoint
from mee_jax.training.config import PRESETS, parse_args
from mee_jax.training.run import load_run, policy_for
from mee_jax.training.step import AXIS, StepOptions, init_state, optimizer_for, train_step_fn

_RNG = np.random.default_rng(0)
STATS = compute_stats([_RNG.normal(size=(6, 8))], [_RNG.uniform(-1, 1, (6, 7))], [_RNG.normal(size=(6, 5))])
WORDS = InstructionTokenizer.from_texts(["put the bowl on the plate"])
CONFIG = dataclasses.replace(PRESETS["demo"], observation="low_dim", model_preset="tiny", eval_trials=0, ema_decay=0.0)
STEPS = 6


def _random_batch(policy, seed: int) -> dict:
    """A batch of the policy's shapes with random values (task ids and token ids kept in range)."""
    rng = np.random.default_rng(seed)
    batch = {}
    for key, spec in example_batch(policy.config).items():
        shape = (4, *spec.shape[1:])
        if np.issubdtype(spec.dtype, np.integer):
            batch[key] = np.zeros(shape, spec.dtype)
        elif spec.dtype == np.bool_:
            batch[key] = np.ones(shape, bool)
        else:
            batch[key] = rng.normal(size=shape).astype(spec.dtype)
    return batch


def _train(ema_decay: float):
    """(raw parameters after each step, the average after the last step, the initial parameters) of STEPS
    steps of the low-dim tiny policy on random batches, one device."""
    policy = policy_for(CONFIG, WORDS, STATS)
    optimizer = optax.adam(1e-2)
    batches = [_random_batch(policy, seed) for seed in range(STEPS)]
    state = init_state(policy, optimizer, jax.random.key(0), batches[0], ema=ema_decay > 0)
    initial = jax.device_get(state.params)
    options = StepOptions(STEPS, lambda s: 1e-2, entropy_every=STEPS, ema_decay=ema_decay)
    step = train_step_fn(policy, optimizer, Objective(loss="mse"), options)
    step = jax.jit(jax.vmap(step, in_axes=(None, None, None), out_axes=(None, None), axis_name=AXIS,
                            axis_size=1))
    raw = []
    for index, batch in enumerate(batches):
        state, _ = step(state, batch, jax.random.key(index))
        raw.append(jax.device_get(state.params))
    return raw, jax.device_get(state.ema_params), initial


def test_the_average_follows_the_float64_recurrence_and_training_is_unchanged():
    decay = 0.9
    raw, ema, initial = _train(decay)
    raw_without, no_ema, _ = _train(0.0)
    assert no_ema is None
    for with_average, without in zip(raw, raw_without, strict=True):  # the average never feeds back
        jax.tree.map(np.testing.assert_array_equal, with_average, without)
    # ema_0 = θ_0; after step t (t = 0, 1, ...): ema ← w_t ema + (1 − w_t) θ_{t+1}, w_t = min(decay, (1+t)/(10+t))
    reference = jax.tree.map(lambda p: np.asarray(p, np.float64), initial)
    for t, params in enumerate(raw):
        weight = min(decay, (1 + t) / (10 + t))
        reference = jax.tree.map(lambda e, p, w=weight: w * e + (1 - w) * np.asarray(p, np.float64), reference,
                                 params)
    jax.tree.map(lambda got, want: np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7), ema, reference)
    # and it is not simply the last parameters
    assert any(not np.allclose(a, b) for a, b in zip(jax.tree.leaves(ema), jax.tree.leaves(raw[-1]), strict=True))


def test_a_step_refuses_a_state_without_an_average_when_asked_to_keep_one():
    policy = policy_for(CONFIG, WORDS, STATS)
    optimizer = optax.adam(1e-2)
    batch = _random_batch(policy, 0)
    state = init_state(policy, optimizer, jax.random.key(0), batch)  # no average
    step = train_step_fn(policy, optimizer, Objective(loss="mse"),
                         StepOptions(2, lambda s: 1e-2, entropy_every=2, ema_decay=0.99))
    mapped = jax.vmap(step, in_axes=(None, None, None), out_axes=(None, None), axis_name=AXIS, axis_size=1)
    with pytest.raises(ValueError, match="ema_decay 0.99 needs a state with an average"):
        mapped(state, batch, jax.random.key(0))


@flax.struct.dataclass
class _StateBeforeAverages:
    """The train state as checkpoints were written before ``ema_params`` existed."""

    step: jax.Array
    params: dict
    opt_state: optax.OptState


def _save(run_dir, config, *, ema: bool, old_layout: bool = False):
    """Checkpoint 1 of a run of ``config``: random raw parameters and, with ``ema``, an average of other values.
    Returns (raw, average) as host arrays."""
    policy = policy_for(config, WORDS, STATS)
    batch = jax.tree.map(lambda spec: np.zeros(spec.shape, spec.dtype), example_batch(policy.config))
    state = jax.jit(lambda key: init_state(policy, optimizer_for(config), key, batch, ema=ema))(jax.random.key(1))
    if ema:
        state = state.replace(ema_params=jax.tree.map(lambda p: p + 1.0, state.params))
    if old_layout:
        state = _StateBeforeAverages(step=state.step, params=state.params, opt_state=state.opt_state)
    meta = {"config": config.to_dict(), "stats": STATS.to_dict(), "tokenizer": WORDS.to_dict()}
    checkpoint.save(checkpoint.manager(run_dir), 1, state, meta)
    return jax.device_get(state.params), jax.device_get(getattr(state, "ema_params", None))


def test_a_run_with_an_average_evaluates_it_unless_asked_for_the_raw_parameters(tmp_path):
    config = dataclasses.replace(CONFIG, ema_decay=0.999)
    raw, average = _save(tmp_path / "run", config, ema=True)
    for choice, expected in (("deployed", average), ("ema", average), ("raw", raw)):
        jax.tree.map(np.testing.assert_array_equal, load_run(tmp_path / "run", params=choice).params, expected)


def test_checkpoints_written_before_averages_existed_still_restore(tmp_path):
    raw, _ = _save(tmp_path / "run", CONFIG, ema=False, old_layout=True)
    jax.tree.map(np.testing.assert_array_equal, load_run(tmp_path / "run").params, raw)
    with pytest.raises(ValueError, match=r"checkpoint 1 holds no 'ema_params' \(it has opt_state, params, step\)"):
        load_run(tmp_path / "run", params="ema")
    # the training loop's own restore (the whole state) into a state without an average
    policy = policy_for(CONFIG, WORDS, STATS)
    batch = jax.tree.map(lambda spec: np.zeros(spec.shape, spec.dtype), example_batch(policy.config))
    like = jax.eval_shape(lambda: init_state(policy, optimizer_for(CONFIG), jax.random.key(0), batch))
    restored, _ = checkpoint.restore(checkpoint.manager(tmp_path / "run"), like)
    assert restored.ema_params is None and int(restored.step) == 0
    jax.tree.map(np.testing.assert_array_equal, restored.params, raw)


def test_the_whole_state_round_trips_with_its_average(tmp_path):
    config = dataclasses.replace(CONFIG, ema_decay=0.99)
    raw, average = _save(tmp_path / "run", config, ema=True)
    policy = policy_for(config, WORDS, STATS)
    batch = jax.tree.map(lambda spec: np.zeros(spec.shape, spec.dtype), example_batch(policy.config))
    like = jax.eval_shape(lambda: init_state(policy, optimizer_for(config), jax.random.key(0), batch, ema=True))
    restored, _ = checkpoint.restore(checkpoint.manager(tmp_path / "run"), like)
    jax.tree.map(np.testing.assert_array_equal, restored.params, raw)
    jax.tree.map(np.testing.assert_array_equal, restored.ema_params, average)


@pytest.mark.parametrize("value", ["1.0", "1.5", "-0.1", "nan", "inf"])
def test_an_ema_decay_outside_0_to_1_is_refused_at_parsing(value, capsys):
    with pytest.raises(SystemExit):
        parse_args(["--ema-decay", value])
    assert "ema_decay must be a finite number in [0, 1)" in capsys.readouterr().err


def test_ema_decay_is_a_flag():
    config, _ = parse_args(["--ema-decay", "0.999"])
    assert config.ema_decay == 0.999 and PRESETS["demo"].ema_decay >= 0
