"""Tests of mee_jax.models: shapes, sizes, determinism, overfitting, jitted inference, the error/mask
contract.

The tiny presets run for real (each policy compiles a handful of programs, with XLA's optimisations off: they
cost most of the compile time and nothing here needs them); the paper presets are only traced with
``jax.eval_shape``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mee_jax.batch import OBSERVATION_KEYS, synthetic_batch
from mee_jax.models import POLICY_NAMES, VLA_POLICIES, example_batch, make_policy, parameter_count
from mee_jax.models.count import PAPER_SIZES, count

# Shapes and losses, not speed: compile without XLA's optimisations (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("fast_compiles")

GENERATIVE = ("bc_diffusion", "flow_matching")
# The paper's small models (the VLA families have their own tests, tests/test_vla.py).
SMALL_MODELS = tuple(name for name in POLICY_NAMES if name not in VLA_POLICIES)
KEY = jax.random.key(0)


@dataclasses.dataclass(frozen=True)
class Compiled:
    """A tiny policy, its parameters and its jitted functions (compiled once per test module)."""

    policy: object
    params: object
    errors: object
    act: object


@pytest.fixture(scope="module")
def batch():
    return {key: jnp.asarray(value) for key, value in synthetic_batch(0).items()}


@pytest.fixture(scope="module", params=SMALL_MODELS)
def tiny(request, batch):
    policy = make_policy(request.param, "tiny")
    # Eager: jitting init compiles one random kernel per parameter, which is slower than running them.
    return Compiled(policy, policy.init(KEY, batch), jax.jit(policy.errors), jax.jit(policy.act))


def masked_mse(errors, mask):
    return jnp.sum(jnp.where(mask[..., None], jnp.square(errors), 0.0)) / (jnp.sum(mask) * errors.shape[-1])


def expected_layout(policy, batch_size):
    """The leading axes of the errors: (B, T) for regression heads, (R, B, P) for generative ones."""
    c = policy.config
    if policy.name in GENERATIVE:
        return (c.repeats, batch_size, c.head_steps)
    return (batch_size, c.history)


@pytest.mark.slow
@pytest.mark.parametrize("name", SMALL_MODELS)
def test_paper_preset_shapes_and_size(name):
    policy = make_policy(name, "paper")
    c = policy.config
    assert (policy.history, policy.chunk, c.action_dim, c.image_size) == (10, 10, 7, 128)
    batch = example_batch(c, batch_size=2)
    params = jax.eval_shape(policy.init, KEY, batch)
    errors, mask = jax.eval_shape(policy.errors, params, batch, KEY)
    assert errors.shape == (*expected_layout(policy, 2), 10, 7) and errors.dtype == jnp.float32
    assert mask.shape == errors.shape[:-1] and mask.dtype == jnp.bool_
    observation = {key: batch[key] for key in OBSERVATION_KEYS if key in batch}
    actions = jax.eval_shape(policy.act, params, observation, KEY)
    assert actions.shape == (2, 10, 7) and actions.dtype == jnp.float32
    if name in PAPER_SIZES:
        assert abs(parameter_count(params) / PAPER_SIZES[name] - 1) < 0.3
    if name == "bc_diffusion":
        assert c.repeats == 8


@pytest.mark.parametrize("name", SMALL_MODELS)
def test_tiny_preset_is_small(name):
    assert count(name, "tiny") < 1_000_000


@pytest.mark.slow
def test_tiny_shapes(tiny, batch):
    errors, mask = tiny.errors(tiny.params, batch, KEY)
    assert errors.shape == (*expected_layout(tiny.policy, 4), 4, 7) and errors.dtype == jnp.float32
    assert mask.shape == errors.shape[:-1] and mask.dtype == jnp.bool_
    assert bool(jnp.all(jnp.isfinite(errors)))  # also where masked: `where` gradients stay finite


def test_init_is_deterministic(tiny, batch):
    same = tiny.policy.init(jax.random.key(0), batch)
    other = tiny.policy.init(jax.random.key(1), batch)
    leaves, same_leaves, other_leaves = (jax.tree.leaves(p) for p in (tiny.params, same, other))
    assert all(np.array_equal(a, b) for a, b in zip(leaves, same_leaves))
    assert not all(np.array_equal(a, b) for a, b in zip(leaves, other_leaves))


@pytest.mark.slow
def test_overfits_a_tiny_batch(tiny, batch):
    """Adam on the masked MSE of the errors; generative heads draw the same noise and times at every step."""
    optimizer = optax.adam(3e-3)
    loss = lambda params: masked_mse(*tiny.policy.errors(params, batch, KEY))

    @jax.jit
    def step(params, state):
        value, grads = jax.value_and_grad(loss)(params)
        updates, state = optimizer.update(grads, state)
        return optax.apply_updates(params, updates), state, value

    # A Python loop: with XLA's optimisations off, a lax.scan over the steps runs far slower than this.
    params, state = tiny.params, optimizer.init(tiny.params)
    values = []
    for _ in range(100):
        params, state, value = step(params, state)
        values.append(value)
    assert float(values[-1]) < 0.1 * float(values[0])


def test_act_is_jitted(tiny, batch):
    observation = {key: batch[key] for key in OBSERVATION_KEYS if key in batch}
    actions = tiny.act(tiny.params, observation, jax.random.key(3))
    assert actions.shape == (4, 4, 7) and actions.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(actions)))
    if tiny.policy.name in GENERATIVE:
        np.testing.assert_array_equal(actions, tiny.act(tiny.params, observation, jax.random.key(3)))
        assert not np.allclose(actions, tiny.act(tiny.params, observation, jax.random.key(4)))
    else:  # the chunk predicted at the last history step
        errors, _ = tiny.errors(tiny.params, batch, KEY)
        np.testing.assert_allclose(actions, (errors + batch["actions"])[:, -1], atol=1e-5)


def test_masked_entries_do_not_matter(tiny, batch):
    """Changing masked targets and padded history steps changes neither the mask nor the kept errors."""
    rng = np.random.default_rng(1)
    padded = ~np.asarray(batch["obs_mask"])
    action_mask = np.asarray(batch["action_mask"])
    assert padded.any() and (~action_mask & ~padded[..., None]).any()  # both kinds of padding are exercised
    changed = dict(batch)
    other_actions = 5.0 * rng.normal(size=batch["actions"].shape)
    changed["actions"] = jnp.where(action_mask[..., None], batch["actions"], other_actions)
    for key in ("image", "wrist_image"):
        noise = rng.integers(0, 256, size=batch[key].shape, dtype=np.uint8)
        changed[key] = jnp.where(padded[:, :, None, None, None], noise, batch[key])
    changed["state"] = jnp.where(padded[..., None], 9.0, batch["state"])
    errors, mask = tiny.errors(tiny.params, batch, KEY)
    changed_errors, changed_mask = tiny.errors(tiny.params, changed, KEY)
    np.testing.assert_array_equal(mask, changed_mask)
    assert not bool(jnp.all(mask))
    np.testing.assert_allclose(np.asarray(changed_errors)[mask], np.asarray(errors)[mask], atol=1e-6)


def test_action_errors_rescale_target_errors(tiny, batch):
    """With the same draws, the implied action error is the target error times a per-chunk factor:
    -sqrt((1 - alpha_bar) / alpha_bar) for diffusion (noise errors), 1 - tau in (0, 1] for flow (velocity)."""
    name = tiny.policy.name
    if name not in GENERATIVE:
        pytest.skip("regression heads have one kind of error")
    action = make_policy(name, "tiny", error_kind="action")
    target_errors, mask = tiny.errors(tiny.params, batch, KEY)
    action_errors, action_mask = jax.jit(action.errors)(tiny.params, batch, KEY)
    np.testing.assert_array_equal(mask, action_mask)
    ratio = np.asarray(action_errors / target_errors).reshape(*target_errors.shape[:-2], -1)
    np.testing.assert_allclose(ratio, np.broadcast_to(ratio[..., :1], ratio.shape), rtol=1e-3)
    if name == "bc_diffusion":
        assert np.all(ratio < 0)
    else:
        assert np.all((ratio > 0) & (ratio <= 1 + 1e-6))


def test_make_policy_validates():
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("bc_gmm")
    with pytest.raises(ValueError, match="unknown preset"):
        make_policy("bc_rnn", "huge")
    with pytest.raises(ValueError, match="error_kind"):
        make_policy("flow_matching", error_kind="noise")
    with pytest.raises(ValueError, match="head_steps"):
        make_policy("bc_diffusion", head_steps=3)
    assert make_policy("bc_rnn", vocab_size=100).config.vocab_size == 100
