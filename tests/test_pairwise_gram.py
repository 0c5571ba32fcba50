"""The streamed kernel sums of mee_jax._pairwise (difference and Gram forms, and ``auto``'s choice between them)
against a float64 NumPy reference of the sum and its gradient, on the inputs a centred Gram form could break."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sharded_losses import AXIS, sharded_value_and_grad

from mee_jax import _pairwise, cw_tmee, ew_tmee, tmee

STREAMED = ["blockwise", "gram", "auto"]


def np_log_kernel_sum(x, y, a, b, sigma):
    """float64 value of log Σ_ij exp(a_i + b_j − ‖x_i − y_j‖²/2σ²) and its gradient w.r.t. x, y, a, b, σ."""
    x, y, a, b = (np.asarray(v, np.float64) for v in (x, y, a, b))
    sq_dist = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    logits = a[:, None] + b[None, :] - sq_dist / (2 * sigma**2)
    peak = logits[np.isfinite(logits)].max()
    value = peak + np.log(np.exp(logits - peak).sum())
    weights = np.exp(logits - value)  # P, Σ P = 1
    rows, cols = weights.sum(1), weights.sum(0)
    grad_x = -(rows[:, None] * x - weights @ y) / sigma**2
    grad_y = -(cols[:, None] * y - weights.T @ x) / sigma**2
    grad_sigma = (weights * sq_dist).sum() / sigma**3
    return value, (grad_x, grad_y, rows, cols, grad_sigma)


def kernel_sum_and_grad(x, y, a, b, sigma, method, block_rows=None):
    def value(x, y, a, b, sigma):
        return _pairwise.log_kernel_sum(x, y, a, b, sigma, method=method, block_rows=block_rows)

    return jax.jit(jax.value_and_grad(value, argnums=(0, 1, 2, 3, 4)))(x, y, a, b, sigma)


def assert_matches_reference(result, expected, value_atol=1e-5, grad_rtol=1e-4):
    (value, grads), (expected_value, expected_grads) = result, expected
    np.testing.assert_allclose(value, expected_value, rtol=1e-5, atol=value_atol)
    for grad, expected_grad in zip(grads, expected_grads):
        grad, expected_grad = np.asarray(grad), np.asarray(expected_grad)
        assert np.all(np.isfinite(grad))
        scale = np.abs(expected_grad).max() + np.finfo(np.float32).tiny
        np.testing.assert_allclose(grad, expected_grad, rtol=grad_rtol, atol=grad_rtol * scale)


def points(seed, shape, scale=1.0, offset=0.0):
    return (offset + np.random.default_rng(seed).normal(size=shape) * scale).astype(np.float32)


def log_weights(seed, n, dropped=0.0):
    rng = np.random.default_rng(seed)
    weights = rng.normal(size=n).astype(np.float32)
    weights[rng.random(n) < dropped] = -np.inf
    return weights


# ---------------------------------------------------------------------------------------------------------
# the sum itself, every streamed form


@pytest.mark.parametrize("method", STREAMED)
@pytest.mark.parametrize("dim", [7, 24])
@pytest.mark.parametrize("block_rows", [None, 8])
def test_cross_sum_with_weights_matches_float64(method, dim, block_rows):
    """A cross sum (x ≠ y, N ≠ M) with log-weights on both sides, in one block and in ragged blocks."""
    x, y = points(0, (37, dim), 0.4), points(1, (29, dim), 0.4, offset=0.3)
    a, b = log_weights(2, 37), log_weights(3, 29)
    expected = np_log_kernel_sum(x, y, a, b, 0.6)
    assert_matches_reference(kernel_sum_and_grad(x, y, a, b, np.float32(0.6), method, block_rows), expected)


@pytest.mark.parametrize("method", STREAMED)
@pytest.mark.parametrize("offset", [1e2, 1e4])
def test_large_common_offset_is_centred_away(method, offset):
    """Points 10²–10⁴ from the origin, O(σ) apart: uncentred, ‖x‖² + ‖y‖² − 2xᵀy would cancel to nothing."""
    x = points(4, (40, 24), 0.3, offset=offset)
    a = log_weights(5, 40)
    expected = np_log_kernel_sum(x, x, a, a, 0.5)
    assert_matches_reference(kernel_sum_and_grad(x, x, a, a, np.float32(0.5), method, block_rows=16), expected)


@pytest.mark.parametrize("method", STREAMED)
def test_tiny_sigma_with_data_within_a_few_sigma(method):
    """σ = 1e-3 with points spread over ~1.5σ (inside the Gram form's exact range), far from the origin."""
    x = points(6, (30, 24), 3e-4, offset=5.0)
    a = np.zeros(30, np.float32)
    expected = np_log_kernel_sum(x, x, a, a, 1e-3)
    assert_matches_reference(
        kernel_sum_and_grad(x, x, a, a, np.float32(1e-3), method, block_rows=7), expected, grad_rtol=2e-4
    )


@pytest.mark.parametrize("method", STREAMED)
@pytest.mark.parametrize("block_rows", [None, 5])
def test_dropped_points_holding_huge_values_do_not_leak(method, block_rows):
    """Dropped points (log-weight −inf) holding ±1e30: they reach neither the centre, the value nor the gradient
    (of x, y or σ), which equal those of the kept points alone."""
    x = points(7, (33, 24), 0.2)
    a = log_weights(8, 33, dropped=0.3)
    dropped = ~np.isfinite(a)
    garbage = x.copy()
    garbage[dropped] = np.where(np.arange(24) % 2, 1e30, -1e30).astype(np.float32)
    value, grads = kernel_sum_and_grad(garbage, garbage, a, a, np.float32(0.5), method, block_rows)
    kept = x[~dropped]
    expected_value, expected_grads = np_log_kernel_sum(kept, kept, a[~dropped], a[~dropped], 0.5)
    np.testing.assert_allclose(value, expected_value, rtol=1e-5)
    for grad, expected_grad in zip(grads[:4], expected_grads[:4]):
        assert np.all(np.isfinite(grad)) and np.all(np.asarray(grad)[dropped] == 0)
        np.testing.assert_allclose(np.asarray(grad)[~dropped], expected_grad, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(grads[4], expected_grads[4], rtol=1e-4)


def np_pulls_by_differences(x, y, a, b, sigma):
    """float64 value and ∂/∂x, ∂/∂y of the kernel sum as Σ_j P_ij (x_i − y_j): no cancellation at any offset."""
    x, y, a, b = (np.asarray(v, np.float64) for v in (x, y, a, b))
    differences = x[:, None, :] - y[None, :, :]
    logits = a[:, None] + b[None, :] - (differences**2).sum(-1) / (2 * sigma**2)
    peak = logits.max()
    value = peak + np.log(np.exp(logits - peak).sum())
    weights = np.exp(logits - value)[:, :, None]
    return value, -(weights * differences).sum(1) / sigma**2, (weights * differences).sum(0) / sigma**2


@pytest.mark.parametrize("block_rows", [None, 6])
def test_huge_kept_points_in_a_cross_sum(block_rows):
    """x ≠ y with kept outliers of 1e30 on both sides, two of them equal (a bad action held over a chunk): the
    centre stays with the bulk, the other points keep their precision, and the outliers' gradients are exactly
    those of the float64 differences (0 for the lone one, and for the pair, whose only partner is each other)."""
    x, y = points(20, (37, 7), 0.3), points(21, (29, 7), 0.3, offset=0.2)
    x[4, 1] = 1e30
    y[[7, 8], 3] = -1e30
    a, b = log_weights(22, 37), log_weights(23, 29)
    value, (grad_x, grad_y, *_) = kernel_sum_and_grad(x, y, a, b, np.float32(0.5), "blockwise", block_rows)
    expected_value, expected_x, expected_y = np_pulls_by_differences(x, y, a, b, 0.5)
    np.testing.assert_allclose(value, expected_value, rtol=1e-6)
    for grad, expected in ((grad_x, expected_x), (grad_y, expected_y)):
        assert np.all(np.isfinite(grad))
        np.testing.assert_allclose(grad, expected, rtol=1e-4, atol=1e-5 * np.abs(expected).max())
    assert np.all(np.asarray(grad_x)[4] == 0) and np.all(np.asarray(grad_y)[[7, 8]] == 0)


def test_product_pulls_are_taken_within_64_sigma_only():
    """The backward pass's choice: matrix products while every kept centred point is within 64σ, else the
    pairs' differences (a kept point at 65σ switches it; a dropped one does not)."""
    x = points(24, (20, 7), 0.3)
    a = np.zeros(20, np.float32)
    for outlier, dropped, expected in ((60 * 0.5, False, True), (65 * 0.5, False, False), (1e30, True, True)):
        far, weights = x.copy(), a.copy()
        far[3, 0] = outlier
        if dropped:
            weights[3] = -np.inf
        centred, _ = _pairwise._centred(far, far, weights, weights)
        assert bool(_pairwise.products_are_exact(centred, centred, jnp.float32(0.5))) == expected, outlier


@pytest.mark.parametrize("method", ["blockwise", "auto"])
def test_a_point_is_at_distance_zero_from_itself(method):
    """Errors ~1e4 apart with σ = 1e-3: only the N self-pairs count, so log Σ = log N exactly. A centre rounded
    differently for x and y (one fused multiply-add apart) made the self-distances ~ε·|x| ≈ σ."""
    x = points(9, (24, 7), 1e4)
    a = np.zeros(24, np.float32)
    for block_rows in (None, 10):  # under jit, where XLA fuses the centring into its consumers

        def log_sum(x, block_rows=block_rows):
            return _pairwise.log_kernel_sum(x, x, a, a, 1e-3, method=method, block_rows=block_rows)

        np.testing.assert_allclose(jax.jit(log_sum)(x), np.log(24), rtol=1e-6)
        value = tmee(x, sigma=1e-3, method=method, block_rows=block_rows)
        np.testing.assert_allclose(value, np.log(24), rtol=1e-6)


@pytest.mark.parametrize("method", STREAMED)
@pytest.mark.parametrize("block_rows", [None, 4])
def test_tiny_weights_and_nothing_kept(method, block_rows):
    """Log-weights around −300 (a sum far below float32's range, kept in log space), one row dropped; and every
    point dropped: −inf with zero, finite gradients."""
    x = points(19, (9, 24), 0.3)
    a = log_weights(20, 9) - 300.0
    a[3] = -np.inf
    expected = np_log_kernel_sum(x, x, a, a, 0.5)
    assert_matches_reference(kernel_sum_and_grad(x, x, a, a, np.float32(0.5), method, block_rows), expected)
    nothing = np.full(9, -np.inf, np.float32)
    value, grads = kernel_sum_and_grad(x, x, nothing, nothing, np.float32(0.5), method, block_rows)
    assert value == -np.inf
    assert all(np.all(np.asarray(g) == 0) for g in grads)


# ---------------------------------------------------------------------------------------------------------
# auto's choice


def test_auto_picks_gram_only_where_it_is_exact():
    """D > 16: the Gram form while every kept point lies within 8σ of the centre (float32); else differences."""
    a = np.zeros(20, np.float32)
    cases = {  # (scale, σ): the Gram form is exact enough
        (0.3, 0.5): True,  # ‖x̃‖ ≈ 1.5 = 3σ
        (1e-3, 1e-3): True,
        (1.0, 0.5): False,  # ‖x̃‖ ≈ 5 = 10σ
        (1e-2, 1e-3): False,
        (1e4, 1e3): False,
    }
    for (scale, sigma), expected in cases.items():
        x = points(10, (20, 24), scale, offset=3.0 * scale)
        centred, _ = _pairwise._centred(*_pairwise._centred(x, x, a, a), a, a, centre="mean")  # the Gram form's
        assert bool(_pairwise.gram_is_exact(centred, centred, jnp.float32(sigma))) == expected, (scale, sigma)
        np.testing.assert_allclose(
            _pairwise.log_kernel_sum(x, x, a, a, sigma), np_log_kernel_sum(x, x, a, a, sigma)[0], rtol=1e-5
        )
    with jax.enable_x64(True):  # float64: a range 2²⁹ times larger (ε² smaller)
        x = points(10, (20, 24), 1.0).astype(np.float64)
        centred, _ = _pairwise._centred(x, x, a.astype(np.float64), a.astype(np.float64))
        assert bool(_pairwise.gram_is_exact(centred, centred, jnp.float64(0.5)))


def test_auto_at_small_dimension_traces_only_the_difference_form():
    """D ≤ 16 (the paper's step granularity, D = 7): auto is the difference form, with no branch in the program."""
    x = points(11, (50, 7), 0.5)
    a = np.zeros(50, np.float32)
    jaxpr = jax.make_jaxpr(lambda x: _pairwise.log_kernel_sum(x, x, a, a, 0.5))(x)
    assert "cond" not in {eqn.primitive.name for eqn in jaxpr.jaxpr.eqns}
    wide = points(11, (50, 24), 0.5)
    jaxpr = jax.make_jaxpr(lambda x: _pairwise.log_kernel_sum(x, x, a, a, 0.5))(wide)
    assert "cond" in {eqn.primitive.name for eqn in jaxpr.jaxpr.eqns}


@pytest.mark.parametrize("name", ["tmee", "cw_tmee", "ew_tmee"])
@pytest.mark.parametrize("scale,sigma", [(1e-6, 1e-3), (1e-2, 1e-3), (1.0, 0.5), (1e4, 1e3), (1.0, 1e3)])
def test_losses_at_wide_dimension_match_dense_on_both_sides_of_the_gate(name, scale, sigma):
    """D = 24, where auto chooses at run time: value and gradient equal the dense reference, masked or not."""
    loss = {"tmee": tmee, "cw_tmee": cw_tmee, "ew_tmee": ew_tmee}[name]
    errors = points(12, (4, 6, 24), scale)
    where = np.random.default_rng(13).random((4, 6)) > 0.3
    garbage = errors.copy()
    garbage[~where] = np.nan
    bandwidths = {"sigma": sigma} if name == "tmee" else {"sigma": sigma, "sigma_w": sigma}

    def value_and_grad(e, method):
        return jax.value_and_grad(lambda e: loss(e, **bandwidths, where=where, method=method, block_rows=5))(e)

    expected, expected_grad = value_and_grad(errors, "dense")
    # Where every kernel but the self-pairs underflows, the true gradient is ~0 and the Gram form's VJP
    # r_i e_i − (P e)_i leaves float32 cancellation noise of order ε·|e − c|/σ² (c the centre): the gradient is
    # compared to within 1e-5 of that scale.
    kept = errors[where]
    natural_scale = np.abs(kept - kept.mean(0)).max() / sigma**2
    for method in STREAMED:
        value, grad = value_and_grad(garbage, method)
        assert np.isfinite(value) and np.all(np.isfinite(grad)) and np.all(grad[~where] == 0), method
        if method == "gram" and scale / sigma > 1.0:
            continue  # outside the Gram form's range: auto does not take it there (test above)
        np.testing.assert_allclose(value, expected, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(grad, expected_grad, rtol=1e-3, atol=1e-5 * natural_scale)


def test_float64_gram_with_x64():
    x = np.random.default_rng(14).normal(size=(30, 24)) * 0.5
    a = np.random.default_rng(15).normal(size=30)
    with jax.enable_x64(True):
        for method in STREAMED:
            value, grads = kernel_sum_and_grad(x, x, a, a, np.float64(0.5), method, block_rows=7)
            expected_value, expected_grads = np_log_kernel_sum(x, x, a, a, 0.5)
            assert value.dtype == jnp.float64 and all(g.dtype == jnp.float64 for g in grads)
            np.testing.assert_allclose(value, expected_value, rtol=1e-12)
            for grad, expected_grad in zip(grads, expected_grads):
                np.testing.assert_allclose(grad, expected_grad, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------------------------------------------------
# shard_map and the default block size


@pytest.mark.parametrize("method,dim", [("gram", 7), ("auto", 24)])
def test_shard_map_global_loss_with_the_gram_form(method, dim):
    """Inside shard_map (varying types checked): the Gram custom VJP, and auto's lax.cond on gathered errors."""
    errors = points(16, (4 * 9, dim), 0.5)
    where = np.random.default_rng(17).random(4 * 9) > 0.25
    values, grads = sharded_value_and_grad(lambda x, w: ew_tmee(x, where=w, axis_name=AXIS, method=method),
                                           errors, where)
    value, grad = jax.value_and_grad(lambda x: ew_tmee(x, where=where, method="dense"))(errors)
    np.testing.assert_allclose(values, np.full(4, value), rtol=1e-5)
    np.testing.assert_allclose(grads, grad, rtol=1e-4, atol=1e-4 * np.abs(grad).max())


def test_default_block_on_cpu_is_about_2_18_pairs_in_32_to_128_rows():
    assert jax.default_backend() == "cpu"
    assert _pairwise.default_block_rows(3_200, 3_200) == 81  # 2¹⁸ // 3,200
    assert _pairwise.default_block_rows(512, 512) == 128
    assert _pairwise.default_block_rows(12_800, 12_800) == 32
    assert _pairwise.default_block_rows(100, 100) == 100
    assert _pairwise.default_block_rows(10, 10**7) == 10


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="method must be 'auto', 'dense', 'blockwise' or 'gram', got 'fast'"):
        tmee(points(18, (5, 3)), method="fast")
