"""The control losses of the study (variance penalty, L1, Huber) and the Objective's base loss, against float64
NumPy references written here; T-MEE's quadratic expansion checked term by term."""

import math

import jax
import numpy as np
import pytest

from mee_jax import Objective, huber, l1, tmee, variance_penalty

# ---------------------------------------------------------------------------------------------------------
# float64 NumPy references


def np_variance_penalty(errors, sigma):
    """Σ_d Var(e_d) / σ² with the population variance (1/N)."""
    errors = np.asarray(errors, np.float64).reshape(-1, np.shape(errors)[-1])
    return errors.var(axis=0).sum() / sigma**2


def np_tmee(errors, sigma):
    """−log(1/N² Σ_ij exp(−‖e_i − e_j‖²/2σ²)), in float64 (no log-sum-exp needed at the σ used here)."""
    errors = np.asarray(errors, np.float64)
    squared = ((errors[:, None, :] - errors[None, :, :]) ** 2).sum(-1)
    return -np.log(np.exp(-squared / (2 * sigma**2)).mean())


def np_huber(errors, delta):
    size = np.abs(np.asarray(errors, np.float64))
    return np.where(size <= delta, 0.5 * size**2, delta * (size - 0.5 * delta)).mean()


def random_errors(seed, shape, scale=0.3):
    return (scale * np.random.default_rng(seed).standard_normal(shape)).astype(np.float32)


CONTROL_LOSSES = {
    "variance": lambda e, w, a=None: variance_penalty(e, sigma=0.5, where=w, axis_name=a),
    "l1": lambda e, w, a=None: l1(e, 0 * e, where=w, axis_name=a),
    "huber": lambda e, w, a=None: huber(e, 0 * e, delta=0.2, where=w, axis_name=a),
}


# ---------------------------------------------------------------------------------------------------------
# values and gradients


def test_variance_penalty_matches_numpy():
    errors = random_errors(0, (5, 3, 7)) + 2.0  # an offset: the variance must not depend on the mean
    for sigma in (0.25, 0.5, 2.0):
        np.testing.assert_allclose(variance_penalty(errors, sigma=sigma), np_variance_penalty(errors, sigma),
                                   rtol=1e-5)


def test_variance_penalty_gradient_is_centred_errors():
    """∂/∂e_i Σ_d Var(e_d)/σ² = 2 (e_i − ē) / (N σ²)."""
    errors = random_errors(1, (12, 4))
    grad = jax.grad(lambda e: variance_penalty(e, sigma=0.5))(errors)
    centred = errors.astype(np.float64) - errors.astype(np.float64).mean(axis=0)
    np.testing.assert_allclose(grad, 2 * centred / (12 * 0.25), rtol=1e-5, atol=1e-8)


def test_tmee_expansion_is_the_variance_penalty():
    """σ²·T-MEE → Σ_d Var(e_d) as σ → ∞, and the next term is exact: with S = Σ_d Var(e_d) and
    M = 1/N² Σ_ij ‖e_i − e_j‖⁴, −log(1 − S/σ² + M/8σ⁴ − …) = S/σ² + (S²/2 − M/8)/σ⁴ + O(σ⁻⁶)."""
    errors = np.random.default_rng(2).standard_normal((40, 3)) * 0.3
    total_variance = errors.var(axis=0).sum()
    fourth = (((errors[:, None, :] - errors[None, :, :]) ** 2).sum(-1) ** 2).mean()
    second_order = total_variance**2 / 2 - fourth / 8
    for sigma in (10.0, 30.0, 100.0):
        remainder = np_tmee(errors, sigma) - np_variance_penalty(errors, sigma)
        np.testing.assert_allclose(sigma**4 * remainder, second_order, rtol=0.02)
    # At the demo's σ = 0.5 and the errors of a trained policy (~0.1 per dimension) the float32 losses agree to
    # a few percent: the scale the variance control is meant to match.
    small = random_errors(3, (256, 7), scale=0.1)
    np.testing.assert_allclose(tmee(small, sigma=0.5), variance_penalty(small, sigma=0.5), rtol=0.15)
    np.testing.assert_allclose(tmee(small, sigma=2.0), variance_penalty(small, sigma=2.0), rtol=0.01)


def test_l1_and_huber_match_numpy():
    predictions, targets = random_errors(4, (6, 3, 5), scale=1.0), random_errors(5, (6, 3, 5), scale=1.0)
    difference = predictions.astype(np.float64) - targets
    np.testing.assert_allclose(l1(predictions, targets), np.abs(difference).mean(), rtol=1e-6)
    for delta in (0.1, 0.5, 3.0):
        np.testing.assert_allclose(huber(predictions, targets, delta=delta), np_huber(difference, delta), rtol=1e-6)
    # A δ above every error makes Huber half the MSE.
    np.testing.assert_allclose(huber(predictions, targets, delta=100.0), 0.5 * (difference**2).mean(), rtol=1e-6)


def test_l1_and_huber_gradients():
    """∂L1/∂p = sign(p − t)/(N·D); ∂Huber/∂p = clip(p − t, −δ, δ)/(N·D)."""
    predictions, targets = random_errors(6, (8, 5), scale=1.0), np.zeros((8, 5), np.float32)
    grad_l1 = jax.grad(lambda p: l1(p, targets))(predictions)
    np.testing.assert_allclose(grad_l1, np.sign(predictions) / 40, rtol=1e-6)
    grad_huber = jax.grad(lambda p: huber(p, targets, delta=0.4))(predictions)
    np.testing.assert_allclose(grad_huber, np.clip(predictions, -0.4, 0.4) / 40, rtol=1e-5)


@pytest.mark.parametrize("name", CONTROL_LOSSES)
def test_dropped_samples_have_no_influence(name):
    errors = random_errors(7, (6, 4, 3))
    where = np.random.default_rng(8).random((6, 4)) > 0.4
    poisoned = np.where(where[..., None], errors, np.nan).astype(np.float32)
    kept = errors[where]
    loss = CONTROL_LOSSES[name]
    value, grad = jax.value_and_grad(lambda e: loss(e, where))(poisoned)
    np.testing.assert_allclose(value, loss(kept, None), rtol=1e-6)
    assert np.all(grad[~where] == 0) and np.all(np.isfinite(grad))
    empty_value, empty_grad = jax.value_and_grad(lambda e: loss(e, np.zeros((6, 4), bool)))(poisoned)
    assert empty_value == 0 and np.all(empty_grad == 0)


def test_bad_bandwidths_are_refused():
    errors = random_errors(9, (4, 3))
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match=f"sigma must be finite and > 0, got {bad}"):
            variance_penalty(errors, sigma=bad)
        with pytest.raises(ValueError, match=f"delta must be finite and > 0, got {bad}"):
            huber(errors, errors, delta=bad)


@pytest.mark.parametrize("name", CONTROL_LOSSES)
def test_pmap_global_controls_equal_single_device(name):
    devices = jax.local_devices()[:4]
    assert len(devices) == 4, "tests/conftest.py sets 4 fake host devices"
    errors = random_errors(10, (16, 2, 5))
    where = np.random.default_rng(11).random((16, 2)) > 0.3
    loss = CONTROL_LOSSES[name]
    values, grads = jax.pmap(lambda e, w: jax.value_and_grad(lambda x: loss(x, w, "batch"))(e),
                             axis_name="batch", devices=devices)(errors.reshape(4, 4, 2, 5), where.reshape(4, 4, 2))
    value, grad = jax.value_and_grad(lambda x: loss(x, where))(errors)
    np.testing.assert_allclose(values, np.full(4, value), rtol=1e-6)
    np.testing.assert_allclose(grads.reshape(errors.shape), grad, rtol=1e-5, atol=1e-9)


# ---------------------------------------------------------------------------------------------------------
# the objective's base loss and regulariser


def test_objective_base_loss_plus_variance():
    errors = random_errors(12, (4, 2, 3, 7))
    where = np.random.default_rng(13).random((4, 2, 3)) > 0.2
    kept = errors[where].astype(np.float64)
    cases = {"mse": (kept**2).mean(), "l1": np.abs(kept).mean(), "huber": np_huber(kept, 0.2)}
    for base, expected_base in cases.items():
        objective = Objective(loss="variance", alpha=0.3, sigma=0.8, base_loss=base, huber_delta=0.2)
        before, _ = objective(errors, where, step=0, total_steps=9)
        after, terms = objective(errors, where, step=3, total_steps=9)
        np.testing.assert_allclose(before, expected_base, rtol=1e-5)
        np.testing.assert_allclose(after, expected_base + 0.3 * np_variance_penalty(kept, 0.8), rtol=1e-5)
        np.testing.assert_allclose(terms["mse"], (kept**2).mean(), rtol=1e-5)  # the MSE is always logged
        assert ("base" in terms) == (base != "mse")


def test_objective_match_gradient_scale_trains_the_scaled_base_only():
    errors = random_errors(14, (4, 2, 3, 7))
    objective = Objective(loss="tmee", alpha=0.5, match_gradient_scale=True)
    value, terms = objective(errors, None, step=8, total_steps=9, base_scale=2.5)
    np.testing.assert_allclose(value, 2.5 * (errors.astype(np.float64) ** 2).mean(), rtol=1e-6)
    assert terms["mee"] == 0 and terms["mee_weight"] == 0 and terms["base_scale"] == 2.5
    reference, base = objective.gradient_scale_references()
    assert (reference.loss, reference.alpha, reference.match_gradient_scale) == ("tmee", 0.5, False)
    assert (base.loss, base.alpha, base.base_loss) == ("mse", 0.0, "mse")


def test_objective_refuses_bad_control_fields():
    with pytest.raises(ValueError, match="base_loss must be one of mse, l1, huber; got 'mae'"):
        Objective(base_loss="mae")
    with pytest.raises(ValueError, match="huber_delta must be finite and > 0, got -1"):
        Objective(huber_delta=-1)
    with pytest.raises(ValueError, match="match_gradient_scale needs a regulariser loss"):
        Objective(loss="mse", match_gradient_scale=True)
    with pytest.raises(ValueError, match="match_gradient_scale needs a regulariser loss"):
        Objective(loss="tmee", alpha=0.0, match_gradient_scale=True)
    with pytest.raises(ValueError, match="match_gradient_scale must be true or false, got 'yes'"):
        Objective(match_gradient_scale="yes")
