"""mee_jax.losses against float64 NumPy references written here, plus the properties the paper relies on."""

import functools
import math
import re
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
from sharded_losses import AXIS, sharded_value_and_grad

from mee_jax import Objective, cw_tmee, error_samples, ew_tmee, mse, tmee
from mee_jax import losses as losses_module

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


def np_mse(predictions, targets):
    return ((np.asarray(predictions, np.float64) - np.asarray(targets, np.float64)) ** 2).mean()


def np_reference(name, errors, sigma=0.5):
    """The float64 value of loss ``name`` (σ_w = σ for the weighted ones) and its gradient."""
    if name == "tmee":
        return np_tmee(errors, sigma), np_tmee_grad(errors, sigma)
    value = NP_REFERENCES[name](errors, sigma, sigma)
    return value, np_numeric_grad(lambda e: NP_REFERENCES[name](e, sigma, sigma), errors)


def primitive_names(jaxpr):
    """Names of every primitive in a (closed) jaxpr, nested jaxprs (jit, cond, scan, ...) included."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for param in eqn.params.values():
            for sub in param if isinstance(param, (tuple, list)) else (param,):
                if hasattr(sub, "eqns"):
                    names |= primitive_names(sub)
    return names


def exploding_mee(samples, **_):
    """A stand-in MEE loss whose value and gradient are NaN wherever it is evaluated."""
    return jnp.sum(jnp.sqrt(-1.0 - jnp.square(samples)))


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
        value, grad = jax.value_and_grad(lambda e, loss=loss: loss(e, where=where))(errors)
        assert value == 0 and np.all(grad == 0)
    assert mse(errors, 0 * errors, where=where) == 0


def test_mse_dropped_nan_reaches_neither_value_nor_gradient():
    """NaN/inf in dropped predictions and targets: the value and gradient of zeros there."""
    predictions, targets = random_errors(30, (6, 4, 7)), random_errors(31, (6, 4, 7))
    where = np.random.default_rng(32).random((6, 4)) > 0.3
    bad_predictions, bad_targets = predictions.copy(), targets.copy()
    bad_predictions[~where], bad_targets[~where] = np.nan, np.inf
    bad_predictions[tuple(np.argwhere(~where)[0])] = -np.inf
    clean_predictions, clean_targets = predictions * where[..., None], targets * where[..., None]

    def value_and_grad(p, t):
        return jax.value_and_grad(lambda p, t: mse(p, t, where=where), argnums=(0, 1))(p, t)

    value, grads = value_and_grad(bad_predictions, bad_targets)
    expected, expected_grads = value_and_grad(clean_predictions, clean_targets)
    assert np.isfinite(value) and all(np.all(np.isfinite(g)) for g in grads)
    np.testing.assert_allclose(value, expected, rtol=1e-7)
    for grad, expected_grad in zip(grads, expected_grads):
        np.testing.assert_array_equal(grad, expected_grad)
        assert np.all(grad[~where] == 0)


@pytest.mark.parametrize("name", ["mse", *LOSSES])
@pytest.mark.parametrize("granularity", ["step", "chunk", "window"])
def test_objective_dropped_nan_reaches_neither_value_nor_gradient(name, granularity):
    errors = random_errors(33, (4, 2, 3, 7), scale=0.5)  # (B, T, K, D)
    where = np.random.default_rng(34).random((4, 2, 3)) > 0.3
    where[0, 0] = False  # one chunk dropped entirely
    garbage = errors.copy()
    garbage[~where] = np.nan
    garbage[0, 0, 0] = np.inf
    objective = Objective(loss=name, alpha=0.3, granularity=granularity)
    for step in (0, 5):  # before and after the switch at step 3 of 9

        def total(e, step=step):
            return objective(e, where, step=step, total_steps=9)[0]

        value, grad = jax.value_and_grad(total)(garbage)
        expected, expected_grad = jax.value_and_grad(total)(errors * where[..., None])
        assert np.isfinite(value) and np.all(np.isfinite(grad)), (step, value)
        np.testing.assert_allclose(value, expected, rtol=1e-6)
        np.testing.assert_allclose(grad, expected_grad, rtol=1e-5, atol=1e-8)
        assert np.all(grad[~where] == 0)


# ---------------------------------------------------------------------------------------------------------
# argument checks


@pytest.mark.parametrize("name", LOSSES)
def test_no_samples_or_no_dimensions_are_refused(name):
    """A zero-size error array is a shape bug (ValueError); a mask that drops every sample gives 0."""
    for shape in [(0, 7), (3, 0, 7)]:
        with pytest.raises(ValueError, match=r"errors must hold at least one sample.*\(" + str(shape[0])):
            LOSSES[name](np.zeros(shape, np.float32))
    for shape in [(5, 0), (0, 0)]:
        with pytest.raises(ValueError, match=r"errors must have D >= 1 .*got shape \(" + str(shape[0])):
            LOSSES[name](np.zeros(shape, np.float32))
    with pytest.raises(ValueError, match="predictions - targets must hold at least one sample"):
        mse(np.zeros((0, 7)), np.zeros((0, 7)))
    with pytest.raises(ValueError, match="predictions - targets must have D >= 1"):
        mse(np.zeros((5, 0)), np.zeros((5, 0)))


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("method", ["auto", "dense", "blockwise"])
def test_block_rows_must_be_positive(name, method):
    errors = random_errors(35, (10, 3))
    for block_rows in (0, -4):
        with pytest.raises(ValueError, match=f"block_rows must be >= 1, got {block_rows}"):
            LOSSES[name](errors, method=method, block_rows=block_rows)


@pytest.mark.parametrize("name", LOSSES)
def test_concrete_bandwidths_must_be_finite_and_positive(name):
    errors = random_errors(36, (10, 3))
    bandwidths = ["sigma"] if name == "tmee" else ["sigma", "sigma_w"]
    for bandwidth in bandwidths:
        for bad in (0.0, -0.5, 0, math.nan, math.inf, np.float32(0.0), np.array(-1.0)):
            message = re.escape(f"{bandwidth} must be finite and > 0, got {bad!r}")
            with pytest.raises(ValueError, match=message):
                LOSSES[name](errors, **{bandwidth: bad})
        with pytest.raises(ValueError, match=f"{bandwidth} must be a scalar, got shape \\(3,\\)"):
            LOSSES[name](errors, **{bandwidth: np.ones(3)})
    # A traced bandwidth cannot be checked eagerly: it is used as given (documented).
    traced = jax.jit(lambda s: LOSSES[name](errors, **{b: s for b in bandwidths}))(0.7)
    np.testing.assert_allclose(traced, LOSSES[name](errors, **{b: 0.7 for b in bandwidths}), rtol=1e-6)


@pytest.mark.parametrize("name", LOSSES)
def test_concrete_jax_array_bandwidths_are_checked_and_traced_bad_ones_give_nan(name):
    """σ enters as σ²: a jax.Array −0.5 acted as +0.5 and 0 or NaN gave inf. Concrete, it is refused like a
    float; traced (inside the caller's jit), a bandwidth that is not > 0 makes the loss NaN."""
    errors = random_errors(39, (10, 3))
    bandwidths = ["sigma"] if name == "tmee" else ["sigma", "sigma_w"]
    for bandwidth in bandwidths:
        for bad in (-0.5, 0.0, math.nan):
            with pytest.raises(ValueError, match=f"{bandwidth} must be finite and > 0, got {bad}"):
                LOSSES[name](errors, **{bandwidth: jnp.float32(bad)})
            traced = jax.jit(lambda s, bandwidth=bandwidth: LOSSES[name](errors, **{bandwidth: s}))(jnp.float32(bad))
            assert np.isnan(traced), (bandwidth, bad, traced)
        with pytest.raises(ValueError, match=f"{bandwidth} must be a number.*got '0.5'"):
            LOSSES[name](errors, **{bandwidth: "0.5"})
    np.testing.assert_allclose(LOSSES[name](errors, sigma=jnp.float32(0.7)), NP_REFERENCES[name](errors, 0.7), rtol=1e-5)


@pytest.mark.parametrize("loss", [*LOSSES.values(), lambda e, where: mse(e, 0 * e, where=where)])
def test_a_non_bool_where_is_refused(loss):
    """A float mask cast to bool kept every nonzero weight (0.1 included) as a whole sample."""
    errors = random_errors(40, (6, 3))
    for mask in (np.full(6, 0.5, np.float32), np.ones(6, np.int32)):
        with pytest.raises(ValueError, match=f"where must be a bool mask of the samples to keep, got dtype {mask.dtype}"):
            loss(errors, where=mask)
    with pytest.raises(ValueError, match="where must be a bool mask"):
        error_samples(errors[None], np.ones((1, 6), np.float32))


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
        grad = jax.grad(lambda s, method=method: tmee(errors, sigma=s, method=method, block_rows=6))(0.7)
        step = 1e-5
        expected = (np_tmee(errors, 0.7 + step) - np_tmee(errors, 0.7 - step)) / (2 * step)
        np.testing.assert_allclose(grad, expected, rtol=1e-3)


# ---------------------------------------------------------------------------------------------------------
# numerical range


def _bandwidths(name: str, sigma: float) -> dict[str, float]:
    """The loss's bandwidths at ``sigma``: σ, and for the weighted losses σ_w = σ."""
    return {"sigma": sigma} if name == "tmee" else {"sigma": sigma, "sigma_w": sigma}


def _dense_and_blockwise(name: str, errors, bandwidths: dict[str, float]):
    """(method, value, gradient) of loss ``name`` on ``errors`` with the dense and the blockwise pairwise sums
    (blocks of 10 rows)."""
    for method in ("dense", "blockwise"):
        value, grad = jax.value_and_grad(
            lambda e, method=method: LOSSES[name](e, **bandwidths, method=method, block_rows=10)
        )(errors)
        yield method, value, grad


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("scale", [1e-6, 1e-2, 1.0, 1e2, 1e4])
@pytest.mark.parametrize("sigma", [1e-3, 0.5, 1e3])
def test_extreme_inputs_stay_finite_and_exact(name, scale, sigma):
    errors = random_errors(11, (24, 7), scale=scale)
    bandwidths = _bandwidths(name, sigma)
    expected = NP_REFERENCES[name](errors, *bandwidths.values())
    for method, value, grad in _dense_and_blockwise(name, errors, bandwidths):
        assert np.isfinite(value) and np.all(np.isfinite(grad)), (method, value)
        np.testing.assert_allclose(value, expected, rtol=1e-4, atol=1e-4)


def np_weighted_reference(name, errors, sigma=0.5):
    """The float64 value of weighted loss ``name`` (σ_w = σ) and its analytic gradient.

    With kernels k_ij, log-weights l (l = log w, w = softmax(−‖e‖²/2σ²)) and pair weights
    P_ij = exp(l_i [+ l_j] + log k_ij − S) of S = log Σ: ∂S/∂e_i = −Σ_j (P_ij + P_ji)(e_i − e_j)/σ² plus
    Σ_k ∂S/∂l_k · ∂l_k/∂e_i, with ∂S/∂l_k the row sums of P (and the column sums for Ew-TMEE) and
    ∂l_k/∂e_i = (δ_ki − w_i)(−e_i/σ²)."""
    errors = np.asarray(errors, np.float64)
    n = len(errors)
    log_w = np_log_weights(errors, sigma)
    log_k = np_log_kernels(errors, sigma)
    if name == "cw_tmee":
        logits = log_w[:, None] + log_k - 2 * math.log(n)
    else:
        logits = log_w[:, None] + log_w[None, :] + log_k
    log_sum = np_logsumexp(logits)
    pairs = np.exp(logits - log_sum)
    symmetric = pairs + pairs.T
    pull = -(symmetric.sum(1, keepdims=True) * errors - symmetric @ errors) / sigma**2
    d_log_w = pairs.sum(1) + (pairs.sum(0) if name == "ew_tmee" else 0.0)
    weights = np.exp(log_w)
    through_weights = (d_log_w - weights * d_log_w.sum())[:, None] * (-errors / sigma**2)
    return -log_sum, -(pull + through_weights)


@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("method", ["auto", "blockwise", "dense"])
def test_one_huge_kept_error_leaves_the_others_exact(name, method):
    """64×7 errors of scale 0.3, one element set to 1e8 … 1e30: robustness to such an impulse is the loss's
    purpose. The outlier's kernels all underflow (it only adds its self-pair), so value and gradient equal the
    float64 reference to float32 rounding and the outlier's own gradient is 0; a centre the outlier could move
    (the float32 mean) lost the other errors' precision to it (T-MEE 1.9542 instead of 1.951714 at 1e8)."""
    base = random_errors(0, (64, 7), scale=0.3)
    compute = jax.jit(jax.value_and_grad(lambda e: LOSSES[name](e, method=method)))
    for outlier in (1e8, 1e12, 1e20, 1e30):
        errors = base.copy()
        errors[5, 2] = outlier
        if name == "tmee":
            expected, expected_grad = np_tmee(errors), np_tmee_grad(errors)
        else:
            expected, expected_grad = np_weighted_reference(name, errors)
        value, grad = compute(errors)
        assert np.isfinite(value) and np.all(np.isfinite(grad)), (outlier, value)
        np.testing.assert_allclose(value, expected, rtol=2e-6, err_msg=f"outlier {outlier:g}")
        scale = np.abs(expected_grad).max()
        np.testing.assert_allclose(grad, expected_grad, rtol=1e-4, atol=1e-5 * scale, err_msg=f"{outlier:g}")
        assert np.all(grad[5] == 0), (outlier, grad[5])
    # The case the loss was found wrong on, pinned by the float64 reference itself.
    errors = base.copy()
    errors[0, 0] = 1e8
    if name == "tmee":
        assert abs(np_tmee(errors) - 1.951714) < 1e-6


def test_weighted_reference_gradient_matches_finite_differences():
    """The analytic float64 gradient used above, checked against central differences once."""
    errors = random_errors(37, (9, 3), scale=0.5)
    for name in ("cw_tmee", "ew_tmee"):
        _, grad = np_weighted_reference(name, errors)
        expected = np_numeric_grad(lambda e, name=name: NP_REFERENCES[name](e, 0.5, 0.5), errors)
        np.testing.assert_allclose(grad, expected, rtol=1e-5, atol=1e-8)


def test_sigma_gradient_stays_finite_beside_a_huge_error():
    """A pair 1e30 apart has d = inf in float32 and weight 0: its share of ∂L/∂σ is 0, not 0·inf = NaN."""
    errors = random_errors(38, (20, 4), scale=0.3)
    errors[3, 1] = 1e30
    for method in ("dense", "blockwise"):
        grad = jax.grad(lambda s, method=method: tmee(errors, sigma=s, method=method))(0.7)
        step = 1e-5
        expected = (np_tmee(errors, 0.7 + step) - np_tmee(errors, 0.7 - step)) / (2 * step)
        np.testing.assert_allclose(grad, expected, rtol=1e-3, err_msg=method)


def test_large_nearby_errors_keep_their_distances():
    """Errors of magnitude 10⁴ that differ by O(σ): a ‖x‖²+‖y‖²−2xy form would lose them to cancellation."""
    errors = (1e4 + random_errors(12, (32, 7), scale=0.3)).astype(np.float32)
    np.testing.assert_allclose(tmee(errors), np_tmee(errors), rtol=1e-3)


# ---------------------------------------------------------------------------------------------------------
# dtypes: 16-bit inputs are computed in float32; gradients come back in the input dtype

LOW_PRECISION = {"bfloat16": (jnp.bfloat16, 8e-3), "float16": (jnp.float16, 2e-3)}  # dtype, gradient rtol


def low_precision(values, dtype):
    """``values`` rounded to ``dtype`` (the array a loss gets) and as float64 (what its reference gets)."""
    rounded = jnp.asarray(values, dtype)
    return rounded, np.asarray(rounded.astype(jnp.float32), np.float64)


def assert_low_precision_grad(grad, expected, rtol):
    """A 16-bit gradient against its float64 reference, up to its rounding (and its underflow to 0)."""
    atol = 1e-3 * np.abs(expected).max() + float(jnp.finfo(grad.dtype).smallest_subnormal)
    np.testing.assert_allclose(np.asarray(grad, np.float32), expected, rtol=rtol, atol=atol)


@pytest.mark.parametrize("dtype_name", LOW_PRECISION)
@pytest.mark.parametrize("name", LOSSES)
def test_16_bit_errors_are_computed_in_float32(dtype_name, name):
    dtype, grad_rtol = LOW_PRECISION[dtype_name]
    errors, reference_errors = low_precision(random_errors(37, (12, 3), scale=0.5), dtype)
    expected, expected_grad = np_reference(name, reference_errors)
    value, grad = jax.value_and_grad(lambda e: LOSSES[name](e))(errors)
    assert value.dtype == jnp.float32 and grad.dtype == dtype
    np.testing.assert_allclose(value, expected, rtol=2e-5, atol=1e-6)
    assert_low_precision_grad(grad, expected_grad, grad_rtol)


@pytest.mark.parametrize("dtype_name", LOW_PRECISION)
def test_16_bit_mse_is_computed_in_float32(dtype_name):
    dtype, grad_rtol = LOW_PRECISION[dtype_name]
    predictions, reference_predictions = low_precision(random_errors(38, (6, 4, 7), scale=200.0), dtype)
    targets, reference_targets = low_precision(random_errors(39, (6, 4, 7), scale=200.0), dtype)
    value, (grad_p, grad_t) = jax.value_and_grad(mse, argnums=(0, 1))(predictions, targets)
    assert value.dtype == jnp.float32 and grad_p.dtype == grad_t.dtype == dtype
    np.testing.assert_allclose(value, np_mse(reference_predictions, reference_targets), rtol=1e-6)
    expected_grad = 2 * (reference_predictions - reference_targets) / reference_predictions.size
    np.testing.assert_allclose(np.asarray(grad_p, np.float32), expected_grad, rtol=grad_rtol, atol=1e-6)
    np.testing.assert_allclose(np.asarray(grad_t, np.float32), -expected_grad, rtol=grad_rtol, atol=1e-6)
    mixed = mse(predictions, reference_targets.astype(np.float32))  # 16-bit and float32 inputs: float32
    assert mixed.dtype == jnp.float32
    np.testing.assert_allclose(mixed, np_mse(reference_predictions, reference_targets), rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("dtype_name", LOW_PRECISION)
@pytest.mark.parametrize("name", LOSSES)
@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e4])
@pytest.mark.parametrize("sigma", [1e-3, 1e3])
def test_16_bit_errors_at_extreme_bandwidths(dtype_name, name, scale, sigma):
    """float16 would overflow 2σ² at σ = 1e3 and flush it to subnormals at σ = 1e-3; float32 does neither."""
    dtype, grad_rtol = LOW_PRECISION[dtype_name]
    errors, reference_errors = low_precision(random_errors(40, (24, 7), scale=scale), dtype)
    bandwidths = _bandwidths(name, sigma)
    expected = NP_REFERENCES[name](reference_errors, *bandwidths.values())
    for method, value, grad in _dense_and_blockwise(name, errors, bandwidths):
        assert value.dtype == jnp.float32 and grad.dtype == dtype
        assert np.isfinite(value) and np.all(np.isfinite(np.asarray(grad, np.float32))), (method, value)
        np.testing.assert_allclose(value, expected, rtol=1e-4, atol=1e-4)
        # Dense only: where every kernel underflows (σ = 1e-3), the blockwise VJP's r_i·e_i − (P·e)_i leaves
        # float32 cancellation noise of order eps·|e|/σ² in place of the exact zero.
        if name == "tmee" and method == "dense":
            assert_low_precision_grad(grad, np_tmee_grad(reference_errors, sigma), grad_rtol)


def test_float64_inputs_stay_float64_with_x64():
    errors64 = np.random.default_rng(41).normal(size=(12, 3)) * 0.5
    with jax.enable_x64(True):
        for name, loss in LOSSES.items():
            value, grad = jax.value_and_grad(loss)(errors64)
            expected, expected_grad = np_reference(name, errors64)
            assert value.dtype == grad.dtype == jnp.float64, name
            np.testing.assert_allclose(value, expected, rtol=1e-12)
            np.testing.assert_allclose(grad, expected_grad, rtol=1e-6, atol=1e-9)
            assert loss(errors64.astype(np.float32)).dtype == jnp.float32, name
        assert mse(errors64, 0 * errors64).dtype == jnp.float64
        assert mse(errors64.astype(np.float32), np.zeros((12, 3), np.float32)).dtype == jnp.float32
        total, terms = Objective()(errors64.reshape(4, 3, 3), None, step=9, total_steps=9)
        assert total.dtype == terms["mse"].dtype == terms["mee"].dtype == jnp.float64


# ---------------------------------------------------------------------------------------------------------
# properties

error_sets = hnp.arrays(
    np.float32,
    hnp.array_shapes(min_dims=2, max_dims=2, min_side=2, max_side=12),
    elements=st.floats(-3, 3, width=32),
)


@pytest.mark.slow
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
    values, grads = sharded_value_and_grad(lambda x, w: tmee(x, where=w, axis_name=AXIS), errors, where)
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


def test_window_granularity_stacks_history_and_chunk_by_hand():
    # (B, T, K, D) = (2, 2, 2, 1): errors[b, t, k, 0].
    errors = np.array([[[[1.0], [2.0]], [[3.0], [4.0]]],
                       [[[np.nan], [6.0]], [[7.0], [8.0]]]], np.float32)
    where = np.array([[[True, False], [True, True]],
                      [[False, True], [False, False]]])
    samples, mask = error_samples(errors, where, granularity="window")
    # Window 0 keeps steps (0,0), (1,0), (1,1): its dropped step (0,1) is zeroed. Window 1 keeps step (0,1):
    # its NaN at the dropped step (0,0) is zeroed too.
    np.testing.assert_array_equal(samples, [[1.0, 0.0, 3.0, 4.0], [0.0, 6.0, 0.0, 0.0]])
    np.testing.assert_array_equal(mask, [True, True])
    _, none_kept = error_samples(errors, np.zeros_like(where), granularity="window")
    np.testing.assert_array_equal(none_kept, [False, False])
    # N = B = 2 samples in R^{T·K·D}: T-MEE = log 2 - log(1 + exp(-‖e_0 - e_1‖² / 2σ²)), σ = 0.5.
    expected = math.log(2) - math.log(1 + math.exp(-(1 + 36 + 9 + 16) / 0.5))
    objective = Objective(loss="tmee", alpha=1.0, warmup_fraction=0.0, granularity="window")
    np.testing.assert_allclose(objective.mee(errors, where), expected, rtol=1e-6)


def test_window_granularity_shapes_and_refusals():
    generative = random_errors(20, (3, 2, 1, 4, 7))  # (R, B, P = 1, K, D): "window" equals "chunk"
    window, window_mask = error_samples(generative, granularity="window")
    chunk, chunk_mask = error_samples(generative, granularity="chunk")
    assert window.shape == (3, 2, 28) and window_mask.shape == (3, 2)
    np.testing.assert_array_equal(window, chunk.reshape(3, 2, 28))
    np.testing.assert_array_equal(window_mask, chunk_mask.reshape(3, 2))
    message = "granularity 'window' needs errors of shape (..., T, K, D), got shape (4, 7)"
    with pytest.raises(ValueError, match=re.escape(message)):
        error_samples(random_errors(21, (4, 7)), granularity="window")
    with pytest.raises(ValueError, match="granularity must be one of step, chunk, window; got 'episode'"):
        error_samples(generative, granularity="episode")


def test_cw_tmee_adaptive_sigma_w_is_sqrt_of_kept_count_over_1000():
    errors = random_errors(22, (8, 3), scale=0.1)
    where = np.array([True, False, True, True, False, True, True, False])  # N = 5 kept
    sigma_w = math.sqrt(5 / 1000)
    expected = np_cw_tmee(errors[where], 0.1, sigma_w)
    adaptive = cw_tmee(errors, sigma=0.1, sigma_w="adaptive", where=where)
    np.testing.assert_allclose(adaptive, expected, rtol=1e-5)
    np.testing.assert_allclose(adaptive, cw_tmee(errors, sigma=0.1, sigma_w=sigma_w, where=where), rtol=1e-6)
    # N counts the kept samples, not all 8; and the option changes the value against the paper's 0.5.
    assert abs(float(adaptive) - np_cw_tmee(errors[where], 0.1, math.sqrt(8 / 1000))) > 1e-3
    assert abs(float(adaptive) - np_cw_tmee(errors[where], 0.1, 0.5)) > 1e-3
    objective = Objective(loss="cw_tmee", sigma=0.1, adaptive_sigma_w=True)
    np.testing.assert_allclose(objective.mee(errors[:, None, :], where[:, None]), expected, rtol=1e-5)
    # No sample kept: 0 and a zero (not NaN) gradient, as with a fixed σ_w.
    nothing = np.zeros(8, bool)
    value, grad = jax.value_and_grad(lambda e: cw_tmee(e, sigma_w="adaptive", where=nothing))(errors)
    assert float(value) == 0.0 and np.all(np.asarray(grad) == 0)


def test_adaptive_sigma_w_is_refused_where_it_means_nothing():
    errors = random_errors(23, (6, 3))
    with pytest.raises(ValueError, match="ew_tmee: sigma_w must be a number > 0, got 'adaptive'"):
        ew_tmee(errors, sigma_w="adaptive")
    with pytest.raises(ValueError, match="cw_tmee: sigma_w must be a number > 0 or 'adaptive', got 'auto'"):
        cw_tmee(errors, sigma_w="auto")
    with pytest.raises(ValueError, match="cw_tmee: sigma_w must be a number > 0 or 'adaptive', got None"):
        cw_tmee(errors, sigma_w=None)
    for loss in ("mse", "tmee", "ew_tmee"):
        message = f"adaptive_sigma_w applies to loss 'cw_tmee' only, got loss '{loss}'"
        with pytest.raises(ValueError, match=message):
            Objective(loss=loss, adaptive_sigma_w=True)
    with pytest.raises(ValueError, match="adaptive_sigma_w must be true or false, got 'yes'"):
        Objective(loss="cw_tmee", adaptive_sigma_w="yes")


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
    before, _ = objective(errors, where, step=0, total_steps=9)
    after, terms_after = objective(errors, where, step=3, total_steps=9)
    np.testing.assert_allclose(before, expected_mse, rtol=1e-5)
    np.testing.assert_allclose(after, expected_mse + 0.3 * expected_mee, rtol=1e-5)
    np.testing.assert_allclose(terms_after["mee"], expected_mee, rtol=1e-5)
    grad_before = jax.grad(lambda e: objective(e, where, step=0, total_steps=9)[0])(errors)
    np.testing.assert_allclose(grad_before[where], 2 * kept / kept.size, rtol=1e-5)


def test_objective_names_a_field_that_is_not_a_number():
    for field in ("alpha", "sigma", "sigma_w", "warmup_fraction"):
        with pytest.raises(ValueError, match=f"{field} must be a number, got '0.5' of type str"):
            Objective(**{field: "0.5"})
    with pytest.raises(ValueError, match="sigma must be a number, got True of type bool"):
        Objective(sigma=True)


def test_objective_rejects_bad_config():
    with pytest.raises(ValueError, match="loss must be one of mse, tmee, cw_tmee, ew_tmee, variance; got 'mae'"):
        Objective(loss="mae")
    with pytest.raises(ValueError, match="granularity must be one of step, chunk, window; got 'episode'"):
        Objective(granularity="episode")
    for bad in (-0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match=f"alpha must be finite and >= 0, got {bad}"):
            Objective(alpha=bad)
    for field in ("sigma", "sigma_w"):
        for bad in (0.0, -1.0, math.nan, math.inf):
            with pytest.raises(ValueError, match=f"{field} must be finite and > 0, got {bad}"):
                Objective(**{field: bad})
    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(ValueError, match=f"warmup_fraction must be in \\[0, 1\\], got {bad}"):
            Objective(warmup_fraction=bad)
    Objective(alpha=0.0, warmup_fraction=0.0)
    Objective(warmup_fraction=1.0)


@pytest.mark.parametrize("name", LOSSES)
def test_objective_warmup_does_not_evaluate_mee(name, monkeypatch):
    """Before the switch the MEE term is skipped (lax.cond): a NaN MEE value and gradient cannot leak in."""
    monkeypatch.setattr(losses_module, "tmee", exploding_mee)
    monkeypatch.setitem(losses_module.MEE_LOSSES, name, exploding_mee)
    errors = random_errors(42, (4, 2, 3, 7), scale=0.5)
    where = np.random.default_rng(43).random((4, 2, 3)) > 0.2
    objective = Objective(loss=name, alpha=0.3)

    def total(e, step):
        return objective(e, where, step=step, total_steps=9)

    expected, expected_grad = jax.value_and_grad(lambda e: mse(e, 0 * e, where=where))(errors)
    for value_and_grad, step in [
        (jax.value_and_grad(total, has_aux=True), 2),  # a Python step
        (jax.jit(jax.value_and_grad(total, has_aux=True)), jnp.asarray(2)),  # a traced step
    ]:
        (value, terms), grad = value_and_grad(errors, step)
        assert np.isfinite(value) and np.all(np.isfinite(grad))
        np.testing.assert_allclose(value, expected, rtol=1e-7)
        np.testing.assert_allclose(grad, expected_grad, rtol=1e-7)
        assert terms["mee"] == 0 and terms["mee_weight"] == 0 and terms["mse"] == value
        (after, _), after_grad = value_and_grad(errors, step + 1)  # the switch: the stand-in is evaluated
        assert np.isnan(after) and np.all(np.isnan(after_grad))


@pytest.mark.parametrize("config", [{"loss": "mse"}, {"loss": "tmee", "alpha": 0.0}])
def test_objective_without_mee_weight_never_evaluates_mee(config, monkeypatch):
    """loss="mse" (and alpha = 0) trace no MEE at any step: no pairwise exp/log in the program at all."""
    errors = random_errors(44, (4, 2, 3, 7))
    objective = Objective(**config)

    def total(e, step):
        return objective(e, None, step=step, total_steps=9)[0]

    for step in (0, 8):
        names = primitive_names(jax.make_jaxpr(jax.value_and_grad(total))(errors, step))
        assert not names & {"exp", "log", "cond"}, names
    weighted = Objective(loss="tmee")
    traced = jax.make_jaxpr(lambda e, step: weighted(e, None, step=step, total_steps=9)[0])(errors, 0)
    assert {"exp", "log", "cond"} <= primitive_names(traced)  # where the MEE term is traced, this sees it

    def forbidden(*_, **__):
        raise AssertionError("the MEE term was evaluated")

    monkeypatch.setattr(losses_module._pairwise, "log_kernel_sum", forbidden)
    monkeypatch.setattr(losses_module, "tmee", forbidden)
    for name in LOSSES:
        monkeypatch.setitem(losses_module.MEE_LOSSES, name, forbidden)
    for step in (0, 8, jnp.asarray(8)):
        value, terms = objective(errors, None, step=step, total_steps=9)
        np.testing.assert_allclose(value, (errors.astype(np.float64) ** 2).mean(), rtol=1e-6)
        assert terms["mee"] == 0 and terms["mee_weight"] == 0


@pytest.mark.parametrize("transform", ["pmap", "shard_map"])
@pytest.mark.parametrize("step", [0, 5])
def test_data_parallel_objective_equals_single_device(transform, step):
    """The MEE term's lax.cond around an all-gather: every device takes the branch of the replicated step."""
    errors, where = _global_and_sharded()  # (36, K=2, D=7)
    objective = Objective(loss="cw_tmee", alpha=0.3)

    def value_and_grad(e, w, s, axis_name=None):
        def total(x):
            return objective(x, w, step=s, total_steps=9, axis_name=axis_name)

        return jax.value_and_grad(total, has_aux=True)(e)

    (value, expected_terms), grad = value_and_grad(errors, where, step)
    assert (expected_terms["mee"] == 0) == (step < 3)
    if transform == "pmap":
        per_device = functools.partial(value_and_grad, axis_name="batch")
        (values, terms), grads = jax.pmap(per_device, axis_name="batch", devices=jax.local_devices()[:4])(
            errors.reshape(4, -1, 2, 7), where.reshape(4, -1, 2), jnp.full(4, step)
        )
        np.testing.assert_allclose(grads.reshape(errors.shape), grad, rtol=1e-5, atol=1e-8)
    else:
        mesh = Mesh(np.array(jax.local_devices()[:4]), ("batch",))
        in_specs = (PartitionSpec("batch"), PartitionSpec("batch"), PartitionSpec())

        def per_shard(e, w, s):
            (shard_value, shard_terms), shard_grad = value_and_grad(e, w, s, axis_name="batch")
            return (shard_value[None], jax.tree.map(lambda t: t[None], shard_terms)), shard_grad

        # Gradients with check_vma=False: mse's psum (mee_jax._collectives.sum_replicated) has no varying-type
        # rule for its custom VJP yet. The forward pass is also checked with the default check_vma=True.
        sharded = jax.shard_map(
            per_shard, mesh=mesh, in_specs=in_specs, out_specs=(PartitionSpec("batch"),) * 2, check_vma=False
        )
        (values, terms), grads = jax.jit(sharded)(errors, where, jnp.asarray(step))
        np.testing.assert_allclose(grads, grad, rtol=1e-5, atol=1e-8)

        def forward(e, w, s):
            shard_value, shard_terms = objective(e, w, step=s, total_steps=9, axis_name="batch")
            return shard_value[None], jax.tree.map(lambda t: t[None], shard_terms)

        checked = jax.shard_map(forward, mesh=mesh, in_specs=in_specs, out_specs=PartitionSpec("batch"))
        checked_values, checked_terms = jax.jit(checked)(errors, where, jnp.asarray(step))
        np.testing.assert_allclose(checked_values, np.full(4, value), rtol=1e-6)
        np.testing.assert_allclose(checked_terms["mee"], np.full(4, expected_terms["mee"]), rtol=1e-6)
    np.testing.assert_allclose(values, np.full(4, value), rtol=1e-6)
    np.testing.assert_allclose(terms["mee"], np.full(4, expected_terms["mee"]), rtol=1e-6)


def test_importing_the_losses_stays_cheap():
    code = "import sys, mee_jax; print(sorted(m for m in ('flax', 'mujoco', 'optax', 'tensorflow_datasets') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
