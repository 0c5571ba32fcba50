"""The "MSE at T-MEE's gradient scale" control of the train step, on a linear model whose gradients NumPy
computes by hand: r = ‖∇(MSE + α·T-MEE)‖ / ‖∇MSE‖ measured at the switch step, then r·MSE trained."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mee_jax.losses import Objective
from mee_jax.training.step import StepOptions, TrainState, make_train_step

FEATURES, DIMS, BATCH = 3, 2, 6
LEARNING_RATE = 0.1


@dataclasses.dataclass(frozen=True)
class LinearPolicy:
    """errors = x·W − y, one chunk step: the least a train step needs of a policy."""

    def errors(self, params, batch, rng):
        del rng
        predictions = batch["x"] @ params["w"]  # (B, D)
        errors = (predictions - batch["y"])[:, None, :]  # (B, K=1, D)
        return errors, jnp.ones(errors.shape[:2], bool)


def np_gradients(w, x, y, sigma):
    """float64 parameter gradients of MSE and of T-MEE for the linear model (Proposition 1 for T-MEE)."""
    errors = x @ w - y  # (B, D)
    mse_grad = x.T @ (2 * errors / errors.size)
    differences = errors[:, None, :] - errors[None, :, :]  # e_i − e_j
    kernels = np.exp(-(differences**2).sum(-1) / (2 * sigma**2))
    tmee_error_grad = 2 / (sigma**2 * kernels.sum()) * (kernels[:, :, None] * differences).sum(1)
    return mse_grad, x.T @ tmee_error_grad


def test_base_scale_is_the_gradient_norm_ratio_at_the_switch_and_scales_mse_after():
    rng = np.random.default_rng(0)
    w = rng.standard_normal((FEATURES, DIMS))
    batches = [{"x": rng.standard_normal((BATCH, FEATURES)), "y": rng.standard_normal((BATCH, DIMS))}
               for _ in range(2)]
    objective = Objective(loss="tmee", alpha=0.5, sigma=0.7, warmup_fraction=0.5, match_gradient_scale=True)
    total_steps = 4  # the switch is step 2
    options = StepOptions(total_steps, optax.constant_schedule(LEARNING_RATE), entropy_every=1)
    step = make_train_step(LinearPolicy(), optax.sgd(LEARNING_RATE), objective, options,
                           devices=jax.local_devices()[:1])

    def device(tree):
        return jax.tree.map(lambda leaf: jnp.asarray(leaf, jnp.float32)[None], tree)

    def run(state_step, params, batch, base_scale):
        state = TrainState(step=jnp.asarray(state_step, jnp.int32), params={"w": params},
                           opt_state=optax.sgd(LEARNING_RATE).init({"w": params}),
                           base_scale=jnp.asarray(base_scale, jnp.float32))
        state = jax.tree.map(lambda leaf: jnp.asarray(leaf)[None], state)
        new_state, metrics = step(state, device(batch), jax.random.key(0)[None])
        return np.asarray(new_state.params["w"][0], np.float64), float(new_state.base_scale[0]), metrics

    # Before the switch: MSE with weight 1, the scale untouched.
    w_after, scale, metrics = run(1, w, batches[0], 1.0)
    mse_grad, _ = np_gradients(w, batches[0]["x"], batches[0]["y"], 0.7)
    assert scale == 1.0 and float(metrics["base_scale"][0]) == 1.0
    np.testing.assert_allclose(w_after, w - LEARNING_RATE * mse_grad, rtol=1e-5, atol=1e-6)

    # At the switch: r from this step's batch and parameters, and the step already trains r·MSE.
    mse_grad, tmee_grad = np_gradients(w, batches[0]["x"], batches[0]["y"], 0.7)
    ratio = np.linalg.norm(mse_grad + 0.5 * tmee_grad) / np.linalg.norm(mse_grad)
    assert ratio > 1.05  # the T-MEE term changes the gradient measurably here, so a wrong r cannot pass
    w_after, scale, metrics = run(2, w, batches[0], 1.0)
    np.testing.assert_allclose(scale, ratio, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["base_scale"][0]), ratio, rtol=1e-5)
    assert float(metrics["mee_weight"][0]) == 0.0 and float(metrics["mee"][0]) == 0.0
    np.testing.assert_allclose(w_after, w - LEARNING_RATE * ratio * mse_grad, rtol=1e-5, atol=1e-6)

    # After it: the measured scale is kept (not measured again on another batch), MSE trained with it.
    w_later, scale_later, _ = run(3, w_after, batches[1], scale)
    mse_grad_later, _ = np_gradients(w_after, batches[1]["x"], batches[1]["y"], 0.7)
    assert scale_later == scale
    np.testing.assert_allclose(w_later, w_after - LEARNING_RATE * scale * mse_grad_later, rtol=1e-5, atol=1e-6)
