"""Tests of the VLA families (mee_jax.models.vla) against independent references: attention masks written out
by hand, the Euler sampler on velocity fields derived in closed form, the positions OFT reads counted by hand,
the errors MEE sees recomputed in NumPy on a 3x2 example, shapes for ``rgb`` and ``low_dim``, and every head's
loss falling on a tiny synthetic set (slow).

Models here are smaller than the ``tiny`` presets (width 16, one block, 16-px images), so that each compiles in
seconds; the presets themselves are only traced with ``jax.eval_shape``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mee_jax.batch import TOKEN_LENGTH, synthetic_batch
from mee_jax.losses import Objective
from mee_jax.models import VLA_POLICIES, example_batch, make_policy, parameter_count
from mee_jax.models.policy import observation_of
from mee_jax.models.vla import backbone, flow, oft, pi0
from mee_jax.training.config import TrainConfig, parse_args
from mee_jax.training.step import with_l1_base

# Shapes and losses, not speed: compile without XLA's optimisations (tests/conftest.py).
pytestmark = pytest.mark.usefixtures("fast_compiles")

KEY = jax.random.key(0)
# The smallest models that keep every part: one block of each kind (GR00T's DiT needs two: cross, then self).
MINIATURE = {"width": 16, "depth": 1, "heads": 2, "image_size": 16, "patch_size": 8, "vocab_size": 32,
             "object_tokens": 2, "chunk": 2}
HEAD_MINIATURE = {
    "vla_gr00t": {"head_width": 16, "head_depth": 2, "head_heads": 2, "future_tokens": 2, "repeats": 2},
    "vla_dual": {"head_width": 16, "head_depth": 2, "head_heads": 2, "future_tokens": 2, "repeats": 2,
                 "encoder_width": 8, "encoder_depth": 1, "encoder_heads": 2},
    "vla_pi0": {"expert_width": 16, "action_pad_dim": 8, "repeats": 2},
    "vla_oft": {"head_hidden": 32},
}


def miniature(name: str, observation: str = "rgb", **overrides):
    object_state_dim = 6 if "low_dim" in observation else 0
    fields = {**MINIATURE, **HEAD_MINIATURE[name], "observation": observation,
              "object_state_dim": object_state_dim, **overrides}
    return make_policy(name, "tiny", **fields)


def batch_of(policy, batch_size: int = 3, seed: int = 0) -> dict[str, jax.Array]:
    c = policy.config
    values = synthetic_batch(seed, batch_size, history=1, chunk=c.chunk, image_size=c.image_size,
                             vocab_size=c.vocab_size, object_state_dim=max(c.object_state_dim, 1))
    values["actions"] = values["actions"][..., : c.action_dim]
    return {key: jnp.asarray(value) for key, value in values.items()}


# --- attention masks --------------------------------------------------------------------------------------------


def test_block_attention_mask_matches_the_rule_written_out():
    """Blocks [0, 0, 1, 2, 2] with token 1 padding: the prefix sees the prefix, block 1 adds itself, block 2
    sees all; nobody sees token 1."""
    valid = jnp.asarray([[True, False, True, True, True]])
    mask = backbone.block_attention_mask(valid, jnp.asarray([0, 0, 1, 2, 2]))
    expected = np.asarray([
        [1, 0, 0, 0, 0],
        [1, 0, 0, 0, 0],
        [1, 0, 1, 0, 0],
        [1, 0, 1, 1, 1],
        [1, 0, 1, 1, 1],
    ], bool)
    np.testing.assert_array_equal(np.asarray(mask[0]), expected)


def test_pi0_expert_mask_state_sees_prefix_and_itself_actions_see_all():
    """Prefix of 3 tokens (the last one padding), chunk 2: rows are [state, action, action] over
    [prefix x3 | state | action x2]."""
    mask = pi0.expert_mask(jnp.asarray([[True, True, False]]), chunk=2)
    expected = np.asarray([
        [1, 1, 0, 1, 0, 0],
        [1, 1, 0, 1, 1, 1],
        [1, 1, 0, 1, 1, 1],
    ], bool)
    np.testing.assert_array_equal(np.asarray(mask[0]), expected)


def test_backbone_prefix_never_sees_the_suffix():
    """Changing the suffix tokens changes the suffix's hidden states and none of the prefix's; changing a word of
    the instruction changes the prefix."""
    policy = miniature("vla_oft")
    config, batch = policy.config, batch_of(policy)
    model = backbone.Backbone(config)
    rng = np.random.default_rng(0)
    suffix = jnp.asarray(rng.normal(size=(3, 4, config.width)), jnp.float32)
    blocks = jnp.ones(4, jnp.int32)
    params = model.init(KEY, batch, suffix, blocks)
    run = jax.jit(lambda b, s: model.apply(params, b, s, blocks).hidden)
    hidden = run(batch, suffix)
    other = run(batch, suffix + 1.0)
    prefix = hidden.shape[1] - 4
    np.testing.assert_allclose(np.asarray(other[:, :prefix]), np.asarray(hidden[:, :prefix]), atol=1e-6)
    assert not np.allclose(np.asarray(other[:, prefix:]), np.asarray(hidden[:, prefix:]))
    reworded = dict(batch, instruction_tokens=batch["instruction_tokens"].at[:, 0].set(
        1 + batch["instruction_tokens"][:, 0] % (config.vocab_size - 1)))
    assert not np.allclose(np.asarray(run(reworded, suffix)[:, :prefix]), np.asarray(hidden[:, :prefix]))


# --- the Euler sampler ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("convention", [flow.GR00T_PATH, flow.PI0_PATH], ids=["gr00t", "pi0"])
def test_path_target_is_its_time_derivative_and_ends_are_noise_and_data(convention):
    rng = np.random.default_rng(0)
    actions, noise = (jnp.asarray(rng.normal(size=(5, 3, 2)), jnp.float32) for _ in range(2))
    at = lambda t: convention.path(actions, noise, jnp.full((5,), t))
    np.testing.assert_allclose(at(convention.noise_time), noise, atol=1e-6)
    np.testing.assert_allclose(at(1.0 - convention.noise_time), actions, atol=1e-6)
    derivative = (at(0.6) - at(0.4)) / 0.2  # the path is linear in t: the difference quotient is exact
    np.testing.assert_allclose(convention.target(actions, noise), derivative, atol=1e-4)


@pytest.mark.parametrize("convention,steps", [(flow.GR00T_PATH, 4), (flow.PI0_PATH, 10)], ids=["gr00t", "pi0"])
def test_euler_on_the_true_field_of_a_point_mass_lands_on_it(convention, steps):
    """For data a* the marginal velocity is the straight line's, (a* - x) / (time left to the data end): Euler
    integrates straight lines exactly, so the families' step counts land on a*."""
    target = jnp.asarray([[0.3, -1.2]])
    data_time = 1.0 - convention.noise_time
    velocity = lambda x, t: (target - x) / (data_time - t)[:, None]
    start = jnp.asarray(np.random.default_rng(0).normal(size=(64, 2)), jnp.float32)
    end = flow.euler_integrate(velocity, start, steps, convention.noise_time, data_time)
    np.testing.assert_allclose(end, jnp.broadcast_to(target, end.shape), atol=1e-5)


@pytest.mark.parametrize("convention", [flow.GR00T_PATH, flow.PI0_PATH], ids=["gr00t", "pi0"])
def test_euler_on_the_true_field_of_a_gaussian_recovers_it(convention):
    """Data N(mu, s^2), noise N(0, 1), x = u * noise + (1 - u) * a with u the weight of the noise (u = 1 - t for
    GR00T, t for pi0): E[x] = (1 - u) mu, Var[x] = u^2 + (1 - u)^2 s^2, and the velocity E[dx/dt | x] is linear in
    x (the Gaussian regression of d(noise - a)/du on x, times du/dt)."""
    mu, s = 1.5, 0.4

    def velocity(x, t):
        u = (t if convention.noise_time == 1.0 else 1.0 - t)[:, None]
        du_dt = 1.0 if convention.noise_time == 1.0 else -1.0
        variance = u**2 + (1 - u) ** 2 * s**2
        covariance = u - (1 - u) * s**2  # Cov(noise - a, x)
        return du_dt * (-mu + covariance / variance * (x - (1 - u) * mu))  # du/dt * E[noise - a | x]

    start = jnp.asarray(np.random.default_rng(1).normal(size=(20000, 1)), jnp.float32)
    end = np.asarray(flow.euler_integrate(velocity, start, 400, convention.noise_time, 1.0 - convention.noise_time))
    assert abs(end.mean() - mu) < 0.02 and abs(end.std() - s) < 0.02


# --- OFT reads its action tokens --------------------------------------------------------------------------------


@pytest.mark.parametrize("observation,tokens", [("rgb", 2 * 2 * 2), ("low_dim", 2)])
def test_oft_decodes_the_hidden_states_after_instruction_and_state_token(observation, tokens):
    """rgb: 2 cameras of (16 / 8)^2 patches; low_dim: 2 object tokens. Then 25 instruction tokens, the state
    token, and K * D = 2 * 7 action tokens, which the head reads in order."""
    policy = miniature("vla_oft", observation)
    c = policy.config
    start = tokens + TOKEN_LENGTH + 1
    np.testing.assert_array_equal(oft.action_token_positions(c), np.arange(start, start + 14))
    batch = batch_of(policy)
    params = policy.init(KEY, batch)
    sequence = policy.module.apply(params, batch, method="sequence")
    assert sequence.shape == (3, start + 14, c.width)
    decoded = policy.module.apply(params, sequence[:, start:start + 14], method="decode")
    np.testing.assert_allclose(policy.act(params, batch, KEY), decoded, atol=1e-6)


# --- what MEE is attached to ------------------------------------------------------------------------------------


def numpy_tmee(errors: np.ndarray, sigma: float) -> float:
    """-log of the mean Gaussian kernel over all pairs of error vectors, float64."""
    errors = np.asarray(errors, np.float64)
    squared = np.sum((errors[:, None] - errors[None]) ** 2, axis=-1)
    return float(-np.log(np.mean(np.exp(-squared / (2 * sigma**2)))))


THREE_ACTIONS = np.asarray([[0.5, -0.25], [1.0, 0.0], [-0.75, 0.5]], np.float32)
THREE_NOISES = np.asarray([[0.1, 0.2], [-0.3, 0.4], [0.0, -1.0]], np.float32)
THREE_TIMES = np.asarray([0.2, 0.5, 0.9], np.float32)


def three_by_two(name: str, **overrides):
    flow_fields = {} if name == "vla_oft" else {"repeats": 1}
    policy = miniature(name, action_dim=2, chunk=1, **flow_fields, **overrides)
    batch = batch_of(policy)
    batch = dict(batch, actions=jnp.asarray(THREE_ACTIONS[:, None, None]),
                 action_mask=jnp.ones((3, 1, 1), bool), obs_mask=jnp.ones((3, 1), bool))
    return policy, batch, policy.init(KEY, batch)


def test_gr00t_mee_sees_prediction_minus_actions_minus_noise():
    """3 samples x 2 dims: x_t = t a + (1 - t) eps built here; the errors are v(x_t, t) - (a - eps), and the
    objective's MEE term is their T-MEE."""
    policy, batch, params = three_by_two("vla_gr00t")
    t = THREE_TIMES[:, None, None]
    noisy = t * THREE_ACTIONS[:, None] + (1 - t) * THREE_NOISES[:, None]  # (3, K=1, 2)
    predicted = policy.module.apply(params, batch, jnp.asarray(noisy[None]), jnp.asarray(THREE_TIMES[None]))
    expected = np.asarray(predicted)[0, :, 0] - (THREE_ACTIONS - THREE_NOISES)
    errors = policy.velocity_errors(params, batch, jnp.asarray(THREE_NOISES[None, :, None]),
                                    jnp.asarray(THREE_TIMES[None]))
    np.testing.assert_allclose(np.asarray(errors)[0, :, 0], expected, atol=1e-5)
    objective = Objective(loss="tmee", alpha=0.01, warmup_fraction=0.0)
    _, terms = objective(errors, jnp.ones(errors.shape[:-1], bool), step=0, total_steps=1)
    assert float(terms["mee"]) == pytest.approx(numpy_tmee(expected, 0.5), rel=1e-4)


def test_pi0_mee_sees_the_real_action_dimensions_only():
    """Actions padded from 2 to 3 dims: x_t = t eps + (1 - t) a on the padded width; the errors are the first 2
    dims of v(x_t, t) - (eps - a)."""
    policy, batch, params = three_by_two("vla_pi0", action_pad_dim=3)
    noise = np.concatenate([THREE_NOISES, [[0.7], [-0.2], [0.3]]], axis=1).astype(np.float32)  # (3, 3)
    padded = np.concatenate([THREE_ACTIONS, np.zeros((3, 1), np.float32)], axis=1)
    t = THREE_TIMES[:, None, None]
    noisy = t * noise[:, None] + (1 - t) * padded[:, None]
    predicted = np.asarray(policy.module.apply(params, batch, jnp.asarray(noisy[None]),
                                               jnp.asarray(THREE_TIMES[None])))[0, :, 0]
    errors = policy.velocity_errors(params, batch, jnp.asarray(noise[None, :, None]), jnp.asarray(THREE_TIMES[None]))
    assert errors.shape[-1] == 2
    np.testing.assert_allclose(np.asarray(errors)[0, :, 0], predicted[:, :2] - (noise - padded)[:, :2], atol=1e-5)


def test_oft_mee_sees_the_action_error_and_its_base_loss_is_l1():
    policy, batch, params = three_by_two("vla_oft")
    assert policy.base_loss == "l1"
    errors, mask = policy.errors(params, batch, KEY)
    expected = np.asarray(policy.act(params, batch, KEY))[:, 0] - THREE_ACTIONS
    np.testing.assert_allclose(np.asarray(errors)[:, 0, 0], expected, atol=1e-6)
    objective = Objective(loss="tmee", alpha=0.01, warmup_fraction=0.0)
    total, terms = with_l1_base(objective(errors, mask, step=0, total_steps=1)[1], errors, mask, None)
    mee = numpy_tmee(expected, 0.5)
    assert float(terms["mee"]) == pytest.approx(mee, rel=1e-4)
    assert float(terms["l1"]) == pytest.approx(float(np.mean(np.abs(expected))), rel=1e-5)
    assert float(total) == pytest.approx(float(np.mean(np.abs(expected))) + 0.01 * mee, rel=1e-5)


def test_l1_base_loss_on_a_hand_computed_example():
    """|errors| kept: 1, 2, 3, 4 (the masked 10s dropped): L1 = 2.5; total = 2.5 + 0.5 * 2."""
    errors = jnp.asarray([[[1.0, -2.0], [10.0, -10.0]], [[3.0, 4.0], [10.0, 10.0]]])
    mask = jnp.asarray([[True, False], [True, False]])
    total, terms = with_l1_base({"mee": jnp.float32(2.0), "mee_weight": jnp.float32(0.5), "mse": 0.0}, errors,
                                mask, None)
    assert float(terms["l1"]) == pytest.approx(2.5) and float(total) == pytest.approx(3.5)


# --- shapes, presets, configs -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", VLA_POLICIES)
@pytest.mark.parametrize("observation", ["rgb", "low_dim"])
@pytest.mark.parametrize("preset", ["tiny", pytest.param("small", marks=pytest.mark.slow)])
def test_shapes_of_the_presets(name, observation, preset):
    policy = make_policy(name, preset, observation=observation, object_state_dim=30 * (observation == "low_dim"))
    c = policy.config
    batch = example_batch(c, batch_size=2)
    params = jax.eval_shape(policy.init, KEY, batch)
    errors, mask = jax.eval_shape(policy.errors, params, batch, KEY)
    lead = (2, 1) if name == "vla_oft" else (c.repeats, 2, 1)
    assert errors.shape == (*lead, 8, 7) and mask.shape == (*lead, 8) and mask.dtype == jnp.bool_
    assert jax.eval_shape(policy.act, params, batch, KEY).shape == (2, 8, 7)
    count = parameter_count(params)
    assert (10e6 <= count <= 20e6) if preset == "small" else count < 1e6


def test_family_defaults_follow_the_anchors():
    gr00t, pi, dual = (make_policy(name, "tiny").config for name in ("vla_gr00t", "vla_pi0", "vla_dual"))
    assert gr00t.integration_steps == 4 and dual.integration_steps == 4 and pi.integration_steps == 10
    assert make_policy("vla_oft", "small").config.residual_blocks == 2
    assert all(make_policy(name, preset).config.chunk == 8 for name in VLA_POLICIES for preset in ("tiny", "small"))
    config, _ = parse_args(["--preset", "vla-demo", "--policy", "vla_pi0"])
    assert (config.policy, config.model_preset, config.suite, config.observation) == ("vla_pi0", "tiny", "spatial",
                                                                                      "low_dim")
    objective = config.objective
    assert objective.alpha == 0.01 and objective.warmup_fraction == pytest.approx(1 / 3) and objective.loss == "tmee"


def test_configs_refuse_what_the_families_cannot_do():
    with pytest.raises(ValueError, match="history must be 1"):
        make_policy("vla_gr00t", history=2)
    with pytest.raises(ValueError, match="patch_size 5 does not divide image_size 32"):
        make_policy("vla_oft", patch_size=5)
    with pytest.raises(ValueError, match="action_pad_dim 4 is below action_dim 7"):
        make_policy("vla_pi0", action_pad_dim=4)
    with pytest.raises(ValueError, match="base_loss"):
        make_policy("vla_oft", base_loss="huber")
    with pytest.raises(ValueError, match="model_preset 'paper' is not a preset of policy 'vla_dual'"):
        TrainConfig(policy="vla_dual", model_preset="paper")


def test_masked_chunk_steps_do_not_reach_the_kept_errors():
    """Actions past the episode end (mask False) may hold anything: the kept velocity errors do not change."""
    policy = miniature("vla_gr00t")
    batch = batch_of(policy)
    params = policy.init(KEY, batch)
    mask = np.asarray(batch["action_mask"])
    assert not mask.all()
    changed = dict(batch, actions=jnp.where(mask[..., None], batch["actions"], 50.0))
    errors, kept = policy.errors(params, batch, KEY)
    changed_errors, _ = policy.errors(params, changed, KEY)
    kept = np.asarray(kept)
    np.testing.assert_allclose(np.asarray(changed_errors)[kept], np.asarray(errors)[kept], atol=1e-5)


@pytest.mark.parametrize("name", ["vla_gr00t", "vla_pi0", "vla_dual"])
def test_flow_heads_tell_chunk_steps_apart(name):
    """The same noisy action at every chunk step: the velocities of the steps differ. The action tokens attend
    to each other bidirectionally, so a head without per-step positions would give every step the same one."""
    policy = miniature(name)
    batch = batch_of(policy)
    params = policy.init(KEY, batch)
    c = policy.config
    noisy = jnp.broadcast_to(jax.random.normal(KEY, (c.repeats, 3, 1, c.model_action_dim)),
                             (c.repeats, 3, c.chunk, c.model_action_dim))
    velocity = np.asarray(policy.module.apply(params, observation_of(batch), noisy, jnp.full((c.repeats, 3), 0.5)))
    assert np.abs(velocity[:, :, 0] - velocity[:, :, 1]).max() > 1e-4


# --- learning ---------------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", VLA_POLICIES)
def test_loss_decreases_on_a_tiny_synthetic_set(name):
    """Adam on 4 low-dim windows for 150 steps: the training loss (MSE of the errors, L1 for OFT; the same noise
    draws before and after) falls to below half."""
    policy = miniature(name, "low_dim")
    batch = batch_of(policy, batch_size=4)
    params = policy.init(KEY, batch)

    def loss(params, rng):
        errors, mask = policy.errors(params, batch, rng)
        kept = jnp.where(mask[..., None], jnp.abs(errors) if policy.base_loss == "l1" else jnp.square(errors), 0.0)
        return jnp.sum(kept) / jnp.sum(mask) / errors.shape[-1]

    optimizer = optax.adam(3e-3)

    @jax.jit
    def train(params):
        def step(carry, rng):
            params, state = carry
            grads = jax.grad(loss)(params, rng)
            updates, state = optimizer.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), None

        (params, _), _ = jax.lax.scan(step, (params, optimizer.init(params)), jax.random.split(KEY, 150))
        return params

    probe = jax.random.key(7)
    before = float(jax.jit(loss)(params, probe))
    after = float(jax.jit(loss)(train(params), probe))
    assert after < 0.5 * before, (before, after)
