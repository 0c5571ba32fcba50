"""mee_jax.losses against float64 NumPy references written here, plus the properties the paper relies on."""

import math
import subprocess
import sys

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.sharding import Mesh, PartitionSpec

from mee_jax import Objective, cw_tmee, error_samples, ew_tmee, mse, tmee

# ---------------------------------------------------------------------------------------------------------
# float64 NumPy references (direct transcriptions of the paper's equations)


def np_logsumexp(values):
    values = np.asarray(values, np.float64)
    peak = values.max()
    return peak + np.log(np.exp(values - peak).sum())


def np_log_kernels(errors, sigma):
    errors = np.asarray(errors, np.float64)
    sq_dist = ((errors[:, None, :] - errors[None, :, :]) ** 2).sum(-1)
    return -sq_dist / (2 * sigma**2)


def np_log_weights(errors, sigma_w):
    logits = -(np.asarray(errors, np.float64) ** 2).sum(-1) / (2 * sigma_w**2)
    return logits - np_logsumexp(logits)


def np_tmee(errors, sigma=0.5):
    n = len(errors)
    return -(np_logsumexp(np_log_kernels(errors, sigma)) - 2 * math.log(n))


def np_cw_tmee(errors, sigma=0.5, sigma_w=0.5):
    n = len(errors)
    log_w = np_log_weights(errors, sigma_w)
    return -np_logsumexp(log_w[:, None] + np_log_kernels(errors, sigma) - 2 * math.log(n))


def np_ew_tmee(errors, sigma=0.5, sigma_w=0.5):
    log_w = np_log_weights(errors, sigma_w)
    return -np_logsumexp(log_w[:, None] + log_w[None, :] + np_log_kernels(errors, sigma))


def np_tmee_grad(errors, sigma=0.5):
    """Proposition 1: ∇_{e_i} T-MEE = −2/(σ² Z) Σ_j k_ij (e_j − e_i)."""
    errors = np.asarray(errors, np.float64)
    kernels = np.exp(np_log_kernels(errors, sigma))
    z = kernels.sum()
    pull = kernels @ errors - kernels.sum(1, keepdims=True) * errors
    return -2.0 / (sigma**2 * z) * pull


def np_numeric_grad(fn, errors, step=1e-5):
    errors = np.asarray(errors, np.float64)
    grad = np.zeros_like(errors)
    for index in np.ndindex(errors.shape):
        plus, minus = errors.copy(), errors.copy()
        plus[index] += step
        minus[index] -= step
        grad[index] = (fn(plus) - fn(minus)) / (2 * step)
    return grad


NP_REFERENCES = {"tmee": np_tmee, "cw_tmee": np_cw_tmee, "ew_tmee": np_ew_tmee}
LOSSES = {"tmee": tmee, "cw_tmee": cw_tmee, "ew_tmee": ew_tmee}


def random_errors(seed, shape, scale=1.0):
    return (np.random.default_rng(seed).normal(size=shape) * scale).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------
# values


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("sigma", [0.5, 2.0])
def test_value_matches_numpy(name, sigma):
    errors = random_errors(0, (4, 3, 5, 7), scale=0.4)  # (B, T, K, D): N = 60 samples
    expected = NP_REFERENCES[name](errors.reshape(-1, 7), sigma)
    np.testing.assert_allclose(LOSSES[name](errors, sigma=sigma), expected, rtol=2e-5, atol=1e-5)


def test_mse_matches_numpy():
    predictions, targets = random_errors(1, (6, 4, 7)), random_errors(2, (6, 4, 7))
    where = np.random.default_rng(3).random((6, 4)) > 0.3
    expected = ((predictions - targets).astype(np.float64)[where] ** 2).mean()
    np.testing.assert_allclose(mse(predictions, targets, where=where), expected, rtol=1e-6)
    np.testing.assert_allclose(mse(predictions, targets), ((predictions - targets) ** 2).mean(), rtol=1e-6)


@pytest.mark.parametrize("name", LOSSES)
def test_jit_equals_eager(name):
    errors = random_errors(4, (40, 7))
    jitted = LOSSES[name](errors)
    with jax.disable_jit():
        eager = LOSSES[name](errors)
    np.testing.assert_allclose(jitted, eager, rtol=1e-6)


# ---------------------------------------------------------------------------------------------------------
# masks


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("method", ["dense", "blockwise"])
def test_dropped_samples_have_no_influence(name, method):
    """A masked loss equals the loss of the kept subset, whatever the dropped samples hold (NaN, inf)."""
    errors = random_errors(5, (30, 7))
    where = np.random.default_rng(6).random(30) > 0.4
    garbage = errors.copy()
    garbage[~where] = np.nan
    garbage[np.flatnonzero(~where)[0]] = np.inf

    def loss(e):
        return LOSSES[name](e, where=where, method=method, block_rows=7)

    value, grad = jax.value_and_grad(loss)(garbage)
    np.testing.assert_allclose(value, NP_REFERENCES[name](errors[where]), rtol=2e-5)
    assert np.all(np.isfinite(grad))
    assert np.all(grad[~where] == 0)
    kept_grad = jax.grad(lambda e: LOSSES[name](e, method=method))(errors[where])
    np.testing.assert_allclose(grad[where], kept_grad, rtol=1e-4, atol=1e-7)


def test_where_shape_is_checked():
    with pytest.raises(ValueError, match="leading shape"):
        tmee(np.zeros((4, 3, 7)), where=np.ones((4,), bool))


def test_empty_selection_gives_zero_and_zero_gradient():
    errors = random_errors(7, (10, 7))
    where = np.zeros(10, bool)
    for loss in LOSSES.values():
        value, grad = jax.value_and_grad(lambda e: loss(e, where=where))(errors)
        assert value == 0 and np.all(grad == 0)
    assert mse(errors, 0 * errors, where=where) == 0


# ---------------------------------------------------------------------------------------------------------
# gradients


@pytest.mark.parametrize("method", ["dense", "blockwise"])
def test_tmee_gradient_is_proposition_1(method):
    errors = random_errors(8, (50, 7), scale=0.5)
    grad = jax.grad(lambda e: tmee(e, method=method, block_rows=16))(errors)
    np.testing.assert_allclose(grad, np_tmee_grad(errors), rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("name", ["cw_tmee", "ew_tmee"])
@pytest.mark.parametrize("method", ["dense", "blockwise"])
def test_weighted_gradients_match_finite_differences(name, method):
    errors = random_errors(9, (12, 3), scale=0.5)
    grad = jax.grad(lambda e: LOSSES[name](e, method=method, block_rows=5))(errors)
    expected = np_numeric_grad(NP_REFERENCES[name], errors)
    np.testing.assert_allclose(grad, expected, rtol=1e-3, atol=1e-6)


def test_sigma_gradient_matches_finite_differences():
    errors = random_errors(10, (20, 4))
    for method in ("dense", "blockwise"):
        grad = jax.grad(lambda s: tmee(errors, sigma=s, method=method, block_rows=6))(0.7)
        step = 1e-5
        expected = (np_tmee(errors, 0.7 + step) - np_tmee(errors, 0.7 - step)) / (2 * step)
        np.testing.assert_allclose(grad, expected, rtol=1e-3)


# ---------------------------------------------------------------------------------------------------------
# numerical range


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("scale", [1e-6, 1e-2, 1.0, 1e2, 1e4])
@pytest.mark.parametrize("sigma", [1e-3, 0.5, 1e3])
def test_extreme_inputs_stay_finite_and_exact(name, scale, sigma):
    errors = random_errors(11, (24, 7), scale=scale)
    bandwidths = {"sigma": sigma} if name == "tmee" else {"sigma": sigma, "sigma_w": sigma}
    expected = NP_REFERENCES[name](errors, *bandwidths.values())
    for method in ("dense", "blockwise"):
        value, grad = jax.value_and_grad(
            lambda e: LOSSES[name](e, **bandwidths, method=method, block_rows=10)
        )(errors)
        assert np.isfinite(value) and np.all(np.isfinite(grad)), (method, value)
        np.testing.assert_allclose(value, expected, rtol=1e-4, atol=1e-4)


def test_large_nearby_errors_keep_their_distances():
    """Errors of magnitude 10⁴ that differ by O(σ): a ‖x‖²+‖y‖²−2xy form would lose them to cancellation."""
    errors = (1e4 + random_errors(12, (32, 7), scale=0.3)).astype(np.float32)
    np.testing.assert_allclose(tmee(errors), np_tmee(errors), rtol=1e-3)


# ---------------------------------------------------------------------------------------------------------
# properties

error_sets = hnp.arrays(
    np.float32,
    hnp.array_shapes(min_dims=2, max_dims=2, min_side=2, max_side=12),
    elements=st.floats(-3, 3, width=32),
)


@settings(max_examples=25, deadline=None)
@given(error_sets, st.randoms(use_true_random=False))
def test_permutation_invariance(errors, random):
    order = list(range(len(errors)))
    random.shuffle(order)
    for loss in LOSSES.values():
        np.testing.assert_allclose(loss(errors), loss(errors[order]), rtol=1e-5, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(error_sets, st.floats(-50, 50))
def test_tmee_translation_invariance(errors, shift):
    np.testing.assert_allclose(tmee(errors), tmee(errors + np.float32(shift)), rtol=1e-4, atol=1e-4)


@settings(max_examples=25, deadline=None)
@given(error_sets, st.floats(0.05, 5.0))
def test_tmee_is_between_zero_and_log_n(errors, sigma):
    value = float(tmee(errors, sigma=sigma))
    assert -1e-5 <= value <= math.log(len(errors)) + 1e-5


def test_tmee_bounds_are_attained():
    """0 for identical errors; log N for errors far apart."""
    assert abs(float(tmee(np.ones((10, 7), np.float32)))) < 1e-6
    far = np.eye(10, 7, dtype=np.float32) * 100.0
    far[7:] = np.arange(3)[:, None] * -100.0
    np.testing.assert_allclose(tmee(far), math.log(10), rtol=1e-6)


@pytest.mark.parametrize("name", LOSSES)
def test_blockwise_equals_dense(name):
    errors = random_errors(13, (5, 9, 7), scale=0.7)  # N = 45, block 8 leaves a ragged last block
    where = np.random.default_rng(14).random((5, 9)) > 0.2

    def loss(method):
        return lambda e: LOSSES[name](e, where=where, method=method, block_rows=8)

    dense_value, dense_grad = jax.value_and_grad(loss("dense"))(errors)
    block_value, block_grad = jax.value_and_grad(loss("blockwise"))(errors)
    np.testing.assert_allclose(block_value, dense_value, rtol=1e-6)
    np.testing.assert_allclose(block_grad, dense_grad, rtol=1e-4, atol=1e-5 * np.abs(dense_grad).max())


def test_auto_uses_blockwise_memory_for_large_n():
    """N = 60,000, D = 7: value and gradient compile to well under the 3 GB budget (O(N·block) temporaries)."""
    value_and_grad = jax.jit(jax.value_and_grad(lambda e: tmee(e)))
    compiled = value_and_grad.lower(jax.ShapeDtypeStruct((60_000, 7), jnp.float32)).compile()
    temporaries = compiled.memory_analysis().temp_size_in_bytes
    assert temporaries < 256 * 2**20, f"{temporaries / 2**20:.0f} MiB of temporaries"


# ---------------------------------------------------------------------------------------------------------
# data parallelism


def _global_and_sharded(num_devices=4, per_device=9):
    errors = random_errors(15, (num_devices * per_device, 2, 7), scale=0.6)
    where = np.random.default_rng(16).random((num_devices * per_device, 2)) > 0.25
    return errors, where


@pytest.mark.parametrize("name", LOSSES)
def test_pmap_global_loss_equals_single_device(name):
    devices = jax.local_devices()[:4]
    assert len(devices) == 4, "tests/conftest.py sets 4 fake host devices"
    errors, where = _global_and_sharded()
    loss = LOSSES[name]

    def per_device(e, w):
        return jax.value_and_grad(lambda x: loss(x, where=w, axis_name="batch"))(e)

    values, grads = jax.pmap(per_device, axis_name="batch", devices=devices)(
        errors.reshape(4, -1, 2, 7), where.reshape(4, -1, 2)
    )
    value, grad = jax.value_and_grad(lambda x: loss(x, where=where))(errors)
    np.testing.assert_allclose(values, np.full(4, value), rtol=1e-6)
    np.testing.assert_allclose(grads.reshape(errors.shape), grad, rtol=1e-5, atol=1e-8)


def test_pmap_global_mse_equals_single_device():
    errors, where = _global_and_sharded()

    def per_device(e, w):
        return jax.value_and_grad(lambda x: mse(x, 0 * x, where=w, axis_name="batch"))(e)

    values, grads = jax.pmap(per_device, axis_name="batch", devices=jax.local_devices()[:4])(
        errors.reshape(4, -1, 2, 7), where.reshape(4, -1, 2)
    )
    value, grad = jax.value_and_grad(lambda x: mse(x, 0 * x, where=where))(errors)
    np.testing.assert_allclose(values, np.full(4, value), rtol=1e-6)
    np.testing.assert_allclose(grads.reshape(errors.shape), grad, rtol=1e-5, atol=1e-9)


def test_shard_map_global_loss_equals_single_device():
    errors, where = _global_and_sharded()
    mesh = Mesh(np.array(jax.local_devices()[:4]), ("batch",))

    def per_shard(e, w):
        value, grad = jax.value_and_grad(lambda x: tmee(x, where=w, axis_name="batch"))(e)
        return value[None], grad

    sharded = jax.shard_map(
        per_shard,
        mesh=mesh,
        in_specs=(PartitionSpec("batch"), PartitionSpec("batch")),
        out_specs=(PartitionSpec("batch"), PartitionSpec("batch")),
    )
    values, grads = jax.jit(sharded)(errors, where)
    value, grad = jax.value_and_grad(lambda x: tmee(x, where=where))(errors)
    np.testing.assert_allclose(values, np.full(4, value), rtol=1e-6)
    np.testing.assert_allclose(grads, grad, rtol=1e-5, atol=1e-8)


# ---------------------------------------------------------------------------------------------------------
# granularity and the objective


def test_chunk_granularity_stacks_chunk_steps():
    errors = random_errors(17, (3, 2, 4, 7))  # (B, T, K, D)
    where = np.ones((3, 2, 4), bool)
    where[0, 1, 2:] = False
    where[2, 0, :] = False
    samples, mask = error_samples(errors, where, granularity="chunk")
    assert samples.shape == (3, 2, 28) and mask.shape == (3, 2)
    assert mask.tolist() == [[True, True], [True, True], [False, True]]
    np.testing.assert_array_equal(samples[0, 1, 14:], 0)
    np.testing.assert_array_equal(samples[1, 0], errors[1, 0].reshape(-1))
    kept = np.stack([errors[b, t].reshape(-1) for b, t in np.ndindex(3, 2) if mask[b, t]])
    kept[1, 14:] = 0
    np.testing.assert_allclose(tmee(samples, where=mask), np_tmee(kept), rtol=1e-5)
    same_samples, same_mask = error_samples(errors, where, granularity="step")
    assert same_samples.shape == errors.shape and np.array_equal(same_mask, where)


def test_objective_schedule_switches_at_one_third():
    objective = Objective(loss="tmee", alpha=0.1)
    weights = [float(objective.mee_weight(step, total_steps=30)) for step in range(30)]
    np.testing.assert_allclose(weights, [0.0] * 10 + [0.1] * 20, rtol=1e-7)
    assert float(Objective(loss="mse").mee_weight(29, 30)) == 0.0
    assert float(Objective(alpha=1.0, warmup_fraction=0.5).mee_weight(4, 9)) == 0.0
    assert float(Objective(alpha=1.0, warmup_fraction=0.5).mee_weight(5, 9)) == 1.0


@pytest.mark.parametrize("name", ["tmee", "cw_tmee", "ew_tmee"])
def test_objective_is_mse_plus_alpha_mee(name):
    errors = random_errors(18, (4, 2, 3, 7), scale=0.5)
    where = np.random.default_rng(19).random((4, 2, 3)) > 0.2
    objective = Objective(loss=name, alpha=0.3, sigma=0.8, sigma_w=0.6)
    kept = errors[where]
    expected_mse = (kept.astype(np.float64) ** 2).mean()
    expected_mee = NP_REFERENCES[name](kept, 0.8, 0.6) if name != "tmee" else np_tmee(kept, 0.8)
    before, terms_before = objective(errors, where, step=0, total_steps=9)
    after, terms_after = objective(errors, where, step=3, total_steps=9)
    np.testing.assert_allclose(before, expected_mse, rtol=1e-5)
    np.testing.assert_allclose(after, expected_mse + 0.3 * expected_mee, rtol=1e-5)
    np.testing.assert_allclose(terms_after["mee"], expected_mee, rtol=1e-5)
    grad_before = jax.grad(lambda e: objective(e, where, step=0, total_steps=9)[0])(errors)
    np.testing.assert_allclose(grad_before[where], 2 * kept / kept.size, rtol=1e-5)


def test_objective_rejects_bad_config():
    with pytest.raises(ValueError, match="loss must be"):
        Objective(loss="mae")
    with pytest.raises(ValueError, match="warmup_fraction"):
        Objective(warmup_fraction=1.5)


def test_importing_the_losses_stays_cheap():
    code = "import sys, mee_jax; print(sorted(m for m in ('flax', 'mujoco', 'optax', 'tensorflow_datasets') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
