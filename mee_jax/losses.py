"""Trajectory-level Minimum-Error-Entropy losses (T-MEE, Cw-TMEE, Ew-TMEE), MSE, and the training objective.

All functions are pure and jit-compiled. ``errors`` has shape ``(..., D)``: every leading axis is a sample axis
(batch B, history T, chunk K, diffusion repeats, ...), flattened into N samples e_i ∈ R^D. ``where`` (the leading
shape) keeps samples; N counts the kept ones, and a dropped sample has no influence on the value or the
gradient, whatever it holds (NaN included).

Every loss is computed in the input dtype promoted to at least float32 (float32 for 16-bit and integer
inputs, float64 for float64 inputs with x64 enabled) and returns a scalar of that dtype; the gradient with
respect to the inputs has the inputs' own dtype.

Arguments are checked eagerly: an error array without samples (a zero-size leading axis) or with D = 0, a
``block_rows`` ≤ 0, a ``where`` that is not a bool array of the errors' leading shape, and a bandwidth
(``sigma``, ``sigma_w``) that is not a number, or a concrete one (Python, NumPy or a ``jax.Array`` outside
``jit``) that is not finite and > 0, raise ``ValueError``. A traced bandwidth cannot be checked before it is used:
one that is not > 0 (or NaN) makes the value NaN, never a plausible number (σ enters only as σ², so −σ would
otherwise act as σ).
:func:`cw_tmee` also takes ``sigma_w="adaptive"``: σ_w = √(N/1000), the authors' code (docs/protocol.md).

With ``axis_name`` (inside ``pmap``/``shard_map``) the errors of all devices are gathered and each device
computes the loss of the *global* batch; the gradient a device gets for its own errors is that of the global
loss (see :mod:`mee_jax._collectives`: combine per-device parameter gradients with ``psum``).

References:
  "Reshaping Action Error Distributions for Reliable Vision-Language-Action Models", Eqs. (t-mee), (mee-obj),
  (total_loss) and the appendix's two-phase schedule.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mee_jax import _collectives, _pairwise
from mee_jax._pairwise import Method

LossName = Literal["mse", "tmee", "cw_tmee", "ew_tmee", "variance"]
BaseLossName = Literal["mse", "l1", "huber"]
Granularity = Literal["step", "chunk", "window"]
GRANULARITIES: tuple[str, ...] = ("step", "chunk", "window")
# ``cw_tmee(sigma_w=ADAPTIVE)``: σ_w = √(N / ADAPTIVE_SIGMA_W_SCALE), N the kept samples (the authors' code).
ADAPTIVE = "adaptive"
ADAPTIVE_SIGMA_W_SCALE = 1000.0

_STATIC = ("axis_name", "method", "block_rows")


def _compute_dtype(dtype: jnp.dtype) -> jnp.dtype:
    """The dtype a loss of ``dtype`` inputs is computed and returned in: float32, or a wider float's own."""
    if not jnp.issubdtype(dtype, jnp.floating):
        return jnp.dtype(jnp.float32)
    return jnp.promote_types(dtype, jnp.float32)


def _is_real_number(value: object) -> bool:
    """Whether ``value`` is a real number (bool excluded): a Python, NumPy or 0-d array one."""
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, float, np.integer, np.floating)):
        return True
    dtype = getattr(value, "dtype", None)
    return dtype is not None and (jnp.issubdtype(dtype, jnp.integer) or jnp.issubdtype(dtype, jnp.floating))


def _check_positive(name: str, value: float) -> None:
    """Refuses anything but a number that is finite and > 0."""
    if not _is_real_number(value):
        raise ValueError(f"{name} must be a number, got {value!r} of type {type(value).__name__}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


def _check_bandwidth(name: str, value: float | jax.Array) -> None:
    """Refuses a bandwidth that is not a real scalar, and a concrete one that is not finite and > 0 (a traced
    one is checked inside the loss: :func:`_nan_unless_positive`)."""
    if not _is_real_number(value):
        raise ValueError(f"{name} must be a number, got {value!r} of type {type(value).__name__}")
    if jnp.ndim(value) != 0:
        raise ValueError(f"{name} must be a scalar, got shape {jnp.shape(value)}")
    if not isinstance(value, jax.core.Tracer):
        _check_positive(name, value if not isinstance(value, jax.Array) else value.item())


def _nan_unless_positive(value: jax.Array, *bandwidths: float | jax.Array | None) -> jax.Array:
    """``value``, or NaN where a (traced) bandwidth is not > 0: a bad σ gives no plausible loss."""
    for bandwidth in bandwidths:
        if bandwidth is not None:
            value = jnp.where(jnp.asarray(bandwidth) > 0, value, jnp.nan)
    return value


def _checked_bandwidths(
    loss: Callable[..., jax.Array] | None = None, *, adaptive_sigma_w: bool = False
) -> Callable[..., jax.Array]:
    """jit-compiles an MEE loss behind an eager check of its ``sigma``/``sigma_w`` (jit would trace them).

    With ``adaptive_sigma_w`` the loss also accepts ``sigma_w="adaptive"``: a string cannot cross ``jit``, so
    the jitted body receives ``sigma_w=None`` for it and derives σ_w from the kept count
    (:func:`_reliability_bandwidth`). ``None`` passed by a caller is refused, so it never means "adaptive" by
    accident.
    """
    if loss is None:
        return functools.partial(_checked_bandwidths, adaptive_sigma_w=adaptive_sigma_w)
    jitted = jax.jit(loss, static_argnames=_STATIC)

    @functools.wraps(loss)
    def checked(errors: jax.Array, **options) -> jax.Array:
        if "sigma_w" in options:
            options["sigma_w"] = _sigma_w_argument(options["sigma_w"], loss.__name__, adaptive_sigma_w)
        if "sigma" in options:
            _check_bandwidth("sigma", options["sigma"])
        return jitted(errors, **options)

    return checked


def _sigma_w_argument(
    value: float | jax.Array | str, loss: str, adaptive_ok: bool
) -> float | jax.Array | None:
    """The ``sigma_w`` the jitted body gets: a checked bandwidth, or None for ``"adaptive"`` where allowed."""
    if isinstance(value, str) or value is None:
        if adaptive_ok and value == ADAPTIVE:
            return None
        allowed = f"a number > 0 or {ADAPTIVE!r}" if adaptive_ok else "a number > 0"
        raise ValueError(f"{loss}: sigma_w must be {allowed}, got {value!r}")
    _check_bandwidth("sigma_w", value)
    return value


def _flatten(errors: jax.Array, where: jax.Array | None, name: str = "errors") -> tuple[jax.Array, jax.Array]:
    """(..., D) errors and (...) mask → (N, D) errors in :func:`_compute_dtype` and (N,) bool mask.

    Raises:
      ValueError: for a scalar, no samples (N = 0 before masking), D = 0, or a mis-shaped ``where``.
    """
    errors = jnp.asarray(errors)
    if errors.ndim < 1:
        raise ValueError(f"{name} must have shape (..., D), got a scalar of shape {errors.shape}")
    if errors.shape[-1] == 0:
        raise ValueError(f"{name} must have D >= 1 action dimensions (last axis), got shape {errors.shape}")
    if errors.size == 0:
        raise ValueError(
            f"{name} must hold at least one sample (leading axes of size > 0), got shape {errors.shape}"
        )
    if where is None:
        mask = jnp.ones(errors.shape[:-1], bool)
    else:
        where = _checked_mask(where)
        if where.shape != errors.shape[:-1]:
            raise ValueError(
                f"where must have the leading shape of {name} {errors.shape[:-1]}, got {where.shape}"
            )
        mask = where
    errors = errors.astype(_compute_dtype(errors.dtype))
    return errors.reshape(-1, errors.shape[-1]), mask.reshape(-1)


def _checked_mask(where: jax.Array) -> jax.Array:
    """``where`` as an array, refused unless bool: a float mask cast to bool would keep every nonzero weight
    (0.1 included) as a whole sample, which is never what a weight meant."""
    where = jnp.asarray(where)
    if where.dtype != jnp.bool_:
        raise ValueError(f"where must be a bool mask of the samples to keep, got dtype {where.dtype}")
    return where


def _kept_samples(
    errors: jax.Array, where: jax.Array | None, axis_name: str | None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Flattened, globally gathered samples with dropped ones zeroed before any arithmetic (so that NaN there
    reaches neither value nor gradient): (N, D) errors, (N,) mask, and the kept count in the errors' dtype."""
    samples, mask = _flatten(errors, where)
    if axis_name is not None:
        samples = _collectives.gather_replicated(samples, axis_name)
        mask = _collectives.gather_mask(mask, axis_name)
    samples = jnp.where(mask[:, None], samples, 0.0)
    return samples, mask, jnp.sum(mask, dtype=samples.dtype)


def _log_keep(mask: jax.Array, dtype: jnp.dtype) -> jax.Array:
    """(N,) log-weights 0 for kept samples, −inf for dropped ones."""
    return jnp.where(mask, jnp.zeros((), dtype), -jnp.inf)


def _reliability_bandwidth(sigma_w: float | jax.Array | None, count: jax.Array) -> float | jax.Array:
    """σ_w itself, or for ``None`` (``sigma_w="adaptive"``) the authors' √(N/1000) of the N kept samples.

    N is floored at 1 so that an empty selection gives a finite σ_w (and a zero, not NaN, gradient); N carries
    no gradient (it counts the mask).
    """
    if sigma_w is not None:
        return sigma_w
    return jnp.sqrt(jnp.maximum(count, 1) / ADAPTIVE_SIGMA_W_SCALE)


def _log_importance_weights(samples: jax.Array, mask: jax.Array, sigma_w: float | jax.Array) -> jax.Array:
    """(N,) log w_i, w = softmax over kept samples of −‖e_i‖²/2σ_w² (the paper's reliability weights)."""
    sigma_w = jnp.asarray(sigma_w, samples.dtype)
    logits = jnp.where(mask, -jnp.sum(jnp.square(samples), axis=-1) / (2.0 * sigma_w**2), -jnp.inf)
    return logits - _pairwise.safe_logsumexp(logits)


def _empty_to_zero(value: jax.Array, count: jax.Array) -> jax.Array:
    """The entropy of an empty error set is undefined: report 0 (and a zero gradient) instead of NaN."""
    return jnp.where(count > 0, value, 0.0)


@functools.partial(jax.jit, static_argnames=("axis_name",))
def mse(
    predictions: jax.Array,
    targets: jax.Array,
    *,
    where: jax.Array | None = None,
    axis_name: str | None = None,
) -> jax.Array:
    """Mean squared error over kept samples and all D dimensions (PyTorch's ``MSELoss`` on kept samples).

    Dropped samples are zeroed before they are squared: NaN or inf there reaches neither value nor gradient.

    Args:
      predictions, targets: (..., D), of at least one sample and D ≥ 1.
      where: (...) bool, samples to keep; default all.
      axis_name: mean over the global batch of a ``pmap``/``shard_map`` axis.

    Returns:
      Scalar in :func:`_compute_dtype` of the inputs; 0 when no sample is kept.
    """
    predictions, targets = jnp.asarray(predictions), jnp.asarray(targets)
    dtype = _compute_dtype(jnp.result_type(predictions, targets))
    errors, mask = _flatten(predictions.astype(dtype) - targets.astype(dtype), where, "predictions - targets")
    squared = jnp.sum(jnp.square(jnp.where(mask[:, None], errors, 0.0)))
    count = jnp.sum(mask, dtype=dtype) * errors.shape[-1]
    if axis_name is not None:
        squared = _collectives.sum_replicated(squared, axis_name)
        count = jax.lax.psum(count, axis_name)
    return squared / jnp.maximum(count, 1)


@_checked_bandwidths
def tmee(
    errors: jax.Array,
    *,
    sigma: float | jax.Array = 0.5,
    where: jax.Array | None = None,
    axis_name: str | None = None,
    method: Method = "auto",
    block_rows: int | None = None,
) -> jax.Array:
    """Trajectory-level MEE: the quadratic Rényi entropy of the error set with a Gaussian kernel (Eq. t-mee).

        T-MEE = −log( 1/N² Σ_ij exp(−‖e_i − e_j‖² / 2σ²) ),   0 ≤ T-MEE ≤ log N.

    Args:
      errors: (..., D) action errors; leading axes are samples (at least one), D ≥ 1.
      sigma: kernel bandwidth σ > 0 (the paper uses 0.5 on normalised actions); refused when concrete and not
        finite and > 0; traced and not > 0, the value is NaN.
      where: (...) bool, samples to keep; default all (any other dtype is refused).
      axis_name: compute the loss of the global batch over this ``pmap``/``shard_map`` axis.
      method: "dense" (N×N logits, plain autodiff: the reference), "blockwise" (streamed differences, O(N·block)
        memory, custom VJP), "gram" (streamed Gram form: faster for large D, exact only for errors within a few
        σ of their centre) or "auto" (the default: blockwise; for D > 16, gram where it is exact; see
        :mod:`mee_jax._pairwise`).
      block_rows: rows per block for the streamed forms, ≥ 1 (default: :func:`mee_jax._pairwise.default_block_rows`).

    Returns:
      Scalar in :func:`_compute_dtype` of ``errors``; 0 when no sample is kept.
    """
    samples, mask, count = _kept_samples(errors, where, axis_name)
    log_keep = _log_keep(mask, samples.dtype)
    log_sum = _pairwise.log_kernel_sum(samples, samples, log_keep, log_keep, sigma, method=method, block_rows=block_rows)
    return _nan_unless_positive(_empty_to_zero(2.0 * jnp.log(jnp.maximum(count, 1)) - log_sum, count), sigma)


@_checked_bandwidths(adaptive_sigma_w=True)
def cw_tmee(
    errors: jax.Array,
    *,
    sigma: float | jax.Array = 0.5,
    sigma_w: float | jax.Array | Literal["adaptive"] = 0.5,
    where: jax.Array | None = None,
    axis_name: str | None = None,
    method: Method = "auto",
    block_rows: int | None = None,
) -> jax.Array:
    """Chunk-weighted T-MEE (Eq. mee-obj with ω_ij = w_i / N²).

        Cw-TMEE = −log Σ_ij (w_i / N²) exp(−‖e_i − e_j‖² / 2σ²),   w = softmax_i(−‖e_i‖² / 2σ_w²).

    The weights emphasise small ("reliable") errors as the anchor of each pair. As the paper defines it,
    Σ_ij ω_ij = 1/N, so the value is ≥ log N (a constant offset; the gradient is unaffected).

    Args: as :func:`tmee`, plus ``sigma_w``, the bandwidth of the reliability weights: a number > 0 (the paper
      fixes it to 0.5), or ``"adaptive"`` for σ_w = √(N/1000) with N the kept samples (of the global batch
      under ``axis_name``), which is what the authors' code uses (docs/protocol.md).

    Returns: as :func:`tmee`.
    """
    samples, mask, count = _kept_samples(errors, where, axis_name)
    log_weights = _log_importance_weights(samples, mask, _reliability_bandwidth(sigma_w, count))
    log_keep = _log_keep(mask, samples.dtype)
    log_sum = _pairwise.log_kernel_sum(
        samples, samples, log_weights, log_keep, sigma, method=method, block_rows=block_rows
    )
    value = _empty_to_zero(2.0 * jnp.log(jnp.maximum(count, 1)) - log_sum, count)
    return _nan_unless_positive(value, sigma, sigma_w)


@_checked_bandwidths
def ew_tmee(
    errors: jax.Array,
    *,
    sigma: float | jax.Array = 0.5,
    sigma_w: float | jax.Array = 0.5,
    where: jax.Array | None = None,
    axis_name: str | None = None,
    method: Method = "auto",
    block_rows: int | None = None,
) -> jax.Array:
    """Element-weighted T-MEE (Eq. mee-obj with ω_ij = w_i w_j): a weighted Rényi entropy, Σ ω = 1.

        Ew-TMEE = −log Σ_ij w_i w_j exp(−‖e_i − e_j‖² / 2σ²),   w = softmax_i(−‖e_i‖² / 2σ_w²).

    Args: as :func:`cw_tmee`.

    Returns: as :func:`tmee`.
    """
    samples, mask, count = _kept_samples(errors, where, axis_name)
    log_weights = _log_importance_weights(samples, mask, sigma_w)
    log_sum = _pairwise.log_kernel_sum(
        samples, samples, log_weights, log_weights, sigma, method=method, block_rows=block_rows
    )
    return _nan_unless_positive(_empty_to_zero(-log_sum, count), sigma, sigma_w)


MEE_LOSSES = {"tmee": tmee, "cw_tmee": cw_tmee, "ew_tmee": ew_tmee}


@functools.partial(jax.jit, static_argnames=("axis_name",))
def _variance_penalty(errors: jax.Array, sigma: float | jax.Array, where: jax.Array | None,
                      axis_name: str | None) -> jax.Array:
    samples, mask, count = _kept_samples(errors, where, axis_name)
    kept = mask[:, None]
    mean = jnp.sum(samples, axis=0) / jnp.maximum(count, 1)  # (D,)
    # Two passes (mean, then squared deviations): no cancellation for errors far from 0.
    deviations = jnp.where(kept, samples - mean, 0.0)  # (N, D)
    variance_sum = jnp.sum(jnp.square(deviations)) / jnp.maximum(count, 1)
    return variance_sum / jnp.square(jnp.asarray(sigma, samples.dtype))


def variance_penalty(
    errors: jax.Array,
    *,
    sigma: float | jax.Array = 0.5,
    where: jax.Array | None = None,
    axis_name: str | None = None,
) -> jax.Array:
    """T-MEE's second-order expansion: the summed per-dimension variance of the errors over σ².

        Var-penalty = Σ_d Var(e_d) / σ²,   Var the population variance (1/N) over the N kept samples.

    Expanding the kernel to first order, 1/N² Σ_ij exp(−‖e_i − e_j‖²/2σ²) ≈ 1 − Σ_d Var(e_d)/σ², so
    T-MEE = −log(...) → Σ_d Var(e_d)/σ² as σ → ∞ (relative error of order Σ_d Var(e_d)/σ²). As a control it has
    T-MEE's scale at the errors of a trained policy but none of its heavy-tail robustness.

    Args: ``errors``, ``sigma``, ``where`` and ``axis_name`` as :func:`tmee` (σ checked the same way).

    Returns: as :func:`tmee` (0 when no sample is kept).
    """
    _check_bandwidth("sigma", sigma)
    return _variance_penalty(errors, sigma, where, axis_name)


def _mean_over_kept(
    elementwise: Callable[[jax.Array], jax.Array],
    predictions: jax.Array,
    targets: jax.Array,
    where: jax.Array | None,
    axis_name: str | None,
) -> jax.Array:
    """Mean of ``elementwise(prediction − target)`` over kept samples and all D dimensions, as :func:`mse`
    computes its mean (dropped samples zeroed first; global under ``axis_name``)."""
    predictions, targets = jnp.asarray(predictions), jnp.asarray(targets)
    dtype = _compute_dtype(jnp.result_type(predictions, targets))
    errors, mask = _flatten(predictions.astype(dtype) - targets.astype(dtype), where, "predictions - targets")
    total = jnp.sum(jnp.where(mask[:, None], elementwise(jnp.where(mask[:, None], errors, 0.0)), 0.0))
    count = jnp.sum(mask, dtype=dtype) * errors.shape[-1]
    if axis_name is not None:
        total = _collectives.sum_replicated(total, axis_name)
        count = jax.lax.psum(count, axis_name)
    return total / jnp.maximum(count, 1)


@functools.partial(jax.jit, static_argnames=("axis_name",))
def l1(
    predictions: jax.Array,
    targets: jax.Array,
    *,
    where: jax.Array | None = None,
    axis_name: str | None = None,
) -> jax.Array:
    """Mean absolute error over kept samples and all D dimensions (the base loss of OpenVLA-OFT).

    Args and returns: as :func:`mse`.
    """
    return _mean_over_kept(jnp.abs, predictions, targets, where, axis_name)


@functools.partial(jax.jit, static_argnames=("axis_name",))
def _huber(predictions: jax.Array, targets: jax.Array, delta: float | jax.Array, where: jax.Array | None,
           axis_name: str | None) -> jax.Array:
    def elementwise(error: jax.Array) -> jax.Array:
        size = jnp.abs(error)
        delta_ = jnp.asarray(delta, error.dtype)
        return jnp.where(size <= delta_, 0.5 * jnp.square(error), delta_ * (size - 0.5 * delta_))

    return _mean_over_kept(elementwise, predictions, targets, where, axis_name)


def huber(
    predictions: jax.Array,
    targets: jax.Array,
    *,
    delta: float | jax.Array = 1.0,
    where: jax.Array | None = None,
    axis_name: str | None = None,
) -> jax.Array:
    """Mean Huber loss over kept samples and all D dimensions (PyTorch's ``HuberLoss`` convention):

        h(x) = x²/2 for |x| ≤ δ,   δ·(|x| − δ/2) beyond,

    quadratic for small errors and linear (gradient bounded by δ) for large ones.

    Args: as :func:`mse`, plus ``delta`` δ > 0 (checked when a Python/NumPy scalar).

    Returns: as :func:`mse`.
    """
    _check_bandwidth("delta", delta)
    return _huber(predictions, targets, delta, where, axis_name)


# The regularisers an Objective adds to its base loss: the MEE losses and T-MEE's quadratic expansion.
REGULARISERS: tuple[str, ...] = (*MEE_LOSSES, "variance")
# The loss names an Objective accepts: "mse" (no regulariser) or a regulariser.
OBJECTIVE_LOSSES: tuple[str, ...] = ("mse", *REGULARISERS)
# The data-fitting term of an Objective.
BASE_LOSSES: tuple[str, ...] = ("mse", "l1", "huber")


def error_samples(
    errors: jax.Array, where: jax.Array | None = None, *, granularity: Granularity = "step"
) -> tuple[jax.Array, jax.Array]:
    """Forms the MEE error samples from action-chunk errors.

    Args:
      errors: (..., K, D) errors of K-step action chunks; (..., T, K, D) for "window".
      where: (..., K) bool mask of valid chunk steps ((..., T, K) for "window"); default all.
      granularity: "step" — one sample per chunk step, vectors in R^D (the paper's Eq. t-mee);
        "chunk" — one sample per chunk, vectors in R^{K·D} (N = B·T for a regression policy);
        "window" — one sample per training window, vectors in R^{T·K·D}: N is the batch size, as in the
        authors' small-model code (docs/protocol.md). A chunk (window) is kept if any of its steps is valid;
        its dropped steps count as zero error. Every policy's errors have a window axis before K: the history
        T of the regression policies, the P = ``head_steps`` trained steps of the generative heads, whose
        errors (R, B, P, K, D) give one sample per noise draw and window (with P = 1, "window" equals
        "chunk").

    Returns:
      (samples, mask): (..., K, D) and (..., K) for "step"; (..., K·D) and (...) for "chunk"; (..., T·K·D) and
      (...) for "window".

    Raises:
      ValueError: for an unknown granularity, a ``where`` not of the errors' leading shape, or "window" errors
        without a T axis (fewer than 3 dimensions).
    """
    errors = jnp.asarray(errors)
    mask = jnp.ones(errors.shape[:-1], bool) if where is None else _checked_mask(where)
    if mask.shape != errors.shape[:-1]:
        raise ValueError(f"where must have shape {errors.shape[:-1]}, got {mask.shape}")
    if granularity == "step":
        return errors, mask
    if granularity == "chunk":
        return _stack_trailing(errors, mask, axes=1)
    if granularity == "window":
        if errors.ndim < 3:
            raise ValueError(
                f"granularity 'window' needs errors of shape (..., T, K, D), got shape {errors.shape}"
            )
        return _stack_trailing(errors, mask, axes=2)
    raise ValueError(f"granularity must be one of {', '.join(GRANULARITIES)}; got {granularity!r}")


def _stack_trailing(errors: jax.Array, mask: jax.Array, axes: int) -> tuple[jax.Array, jax.Array]:
    """Concatenates the ``axes`` sample axes before D into one vector per sample, dropped steps zeroed; the
    stacked sample is kept if any of its steps is."""
    zeroed = jnp.where(mask[..., None], errors, 0.0)
    leading = errors.shape[: errors.ndim - 1 - axes]
    return zeroed.reshape(*leading, -1), jnp.any(mask.reshape(*leading, -1), axis=-1)


class ObjectiveWeights(NamedTuple):
    """The numbers of an :class:`Objective` that may be traced arrays: α, σ, σ_w and the first step with α > 0.

    A population of runs (:mod:`mee_jax.training.population`) trains members that differ in these as one
    program, each member's passed as a scalar array under ``vmap``; a single run passes none, and its
    objective's Python numbers are compiled in as constants (:meth:`Objective.weights`).
    """

    alpha: float | jax.Array
    sigma: float | jax.Array
    sigma_w: float | jax.Array
    switch_step: int | jax.Array


@dataclasses.dataclass(frozen=True)
class Objective:
    """The training objective of Eq. (total_loss) with the paper's two-phase schedule.

    L = MSE + α(step) · MEE, where α(step) = 0 for the first ``warmup_fraction`` of training (MSE alone
    "stabilises the action error distribution") and ``alpha`` afterwards. The MEE term is evaluated only where
    its weight is > 0: not at all for ``loss="mse"`` or ``alpha=0``, and behind ``jax.lax.cond`` on the step
    during the warm-up, so that neither its value nor its gradient is computed there.

    Each field's documentation follows it (``train.py``'s ``--objective.FIELD`` flags show it).
    """

    loss: LossName = "tmee"
    """The regulariser added to the base loss: mse (none, α ≡ 0), tmee, cw_tmee, ew_tmee or variance
    (:func:`variance_penalty`)."""
    alpha: float = 0.1
    """The MEE weight α after the warm-up, finite and ≥ 0 (paper: 0.01, 0.1 or 1.0)."""
    sigma: float = 0.5
    """The kernel bandwidth σ, finite and > 0 (paper: 0.5)."""
    sigma_w: float = 0.5
    """The bandwidth σ_w of the reliability weights of the weighted variants, finite and > 0 (paper: 0.5)."""
    warmup_fraction: float = 1.0 / 3.0
    """The share of training steps with the base loss only, in [0, 1] (paper: 1/3)."""
    granularity: Granularity = "step"
    """The error samples: step (paper), chunk or window (authors' code); see :func:`error_samples`."""
    adaptive_sigma_w: bool = False
    """Cw-TMEE with σ_w = √(N/1000) of the N kept samples (the authors' code) instead of the fixed sigma_w (the
    paper); only for loss cw_tmee, refused otherwise (it would change nothing, and Ew-TMEE's authors' bandwidth
    is not known here). See docs/protocol.md."""
    base_loss: BaseLossName = "mse"
    """The data-fitting term in place of MSE: mse, l1 (:func:`l1`) or huber (:func:`huber`)."""
    huber_delta: float = 1.0
    """Huber's δ, finite and > 0 (used by base_loss huber)."""
    match_gradient_scale: bool = False
    """The control "base loss at the regulariser's gradient scale": the regulariser is never trained; at the
    switch step the train step measures r = ‖∇(base + α·MEE)‖ / ‖∇base‖ (parameter gradients of that step's
    batch) and trains r·base from then on (``base_scale`` in ``__call__``). Needs a regulariser loss and
    alpha > 0."""

    def __post_init__(self):
        if self.loss not in OBJECTIVE_LOSSES:
            raise ValueError(f"loss must be one of {', '.join(OBJECTIVE_LOSSES)}; got {self.loss!r}")
        if self.granularity not in GRANULARITIES:
            raise ValueError(
                f"granularity must be one of {', '.join(GRANULARITIES)}; got {self.granularity!r}"
            )
        if type(self.adaptive_sigma_w) is not bool:  # a ValueError, like every other bad field
            raise ValueError(f"adaptive_sigma_w must be true or false, got {self.adaptive_sigma_w!r}")
        if self.adaptive_sigma_w and self.loss != "cw_tmee":
            raise ValueError(f"adaptive_sigma_w applies to loss 'cw_tmee' only, got loss {self.loss!r}")
        for name in ("alpha", "sigma", "sigma_w", "warmup_fraction", "huber_delta"):
            value = getattr(self, name)
            if not _is_real_number(value):
                raise ValueError(f"{name} must be a number, got {value!r} of type {type(value).__name__}")
        self._check_control_fields()
        if not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise ValueError(f"alpha must be finite and >= 0, got {self.alpha!r}")
        if not 0.0 <= self.warmup_fraction <= 1.0:
            raise ValueError(f"warmup_fraction must be in [0, 1], got {self.warmup_fraction!r}")
        _check_positive("sigma", self.sigma)
        _check_positive("sigma_w", self.sigma_w)

    def _check_control_fields(self) -> None:
        """Refuses a bad base loss, δ or gradient-scale control (the fields of the study's control arms)."""
        if self.base_loss not in BASE_LOSSES:
            raise ValueError(f"base_loss must be one of {', '.join(BASE_LOSSES)}; got {self.base_loss!r}")
        _check_positive("huber_delta", self.huber_delta)
        if type(self.match_gradient_scale) is not bool:
            raise ValueError(f"match_gradient_scale must be true or false, got {self.match_gradient_scale!r}")
        if self.match_gradient_scale and (self.loss not in REGULARISERS or self.alpha == 0):
            raise ValueError("match_gradient_scale needs a regulariser loss "
                             f"({', '.join(REGULARISERS)}) and alpha > 0, got loss {self.loss!r}, alpha {self.alpha!r}")

    def switch_step(self, total_steps: int) -> int:
        """The first step of ``total_steps`` with α > 0: ⌈warmup_fraction · total_steps⌉."""
        return math.ceil(self.warmup_fraction * total_steps)

    def weights(self, total_steps: int) -> ObjectiveWeights:
        """This objective's α, σ, σ_w and switch step as Python numbers (a run of ``total_steps`` steps)."""
        return ObjectiveWeights(self.alpha, self.sigma, self.sigma_w, self.switch_step(total_steps))

    def base(self, errors: jax.Array, where: jax.Array | None, axis_name: str | None = None) -> jax.Array:
        """The configured base loss of (..., K, D) chunk errors (targets 0)."""
        zeros = jnp.zeros_like(errors)
        if self.base_loss == "l1":
            return l1(errors, zeros, where=where, axis_name=axis_name)
        if self.base_loss == "huber":
            return huber(errors, zeros, delta=self.huber_delta, where=where, axis_name=axis_name)
        return mse(errors, zeros, where=where, axis_name=axis_name)

    def gradient_scale_references(self) -> tuple[Objective, Objective]:
        """For ``match_gradient_scale``: (base + α·regulariser, base alone), the two objectives whose parameter
        gradients at the switch step give the base loss's weight r."""
        reference = dataclasses.replace(self, match_gradient_scale=False)
        return reference, dataclasses.replace(reference, loss="mse", alpha=0.0)

    def mee_weight(
        self, step: jax.Array | int, total_steps: int, weights: ObjectiveWeights | None = None
    ) -> jax.Array:
        """α at ``step`` of ``total_steps``: 0 before ⌈warmup_fraction · total_steps⌉, ``alpha`` from then on
        (``weights``' α and switch step in place of this objective's, when given)."""
        if self.loss == "mse":
            return jnp.zeros((), jnp.float32)
        weights = self.weights(total_steps) if weights is None else weights
        return jnp.where(jnp.asarray(step) >= weights.switch_step, weights.alpha, 0.0).astype(jnp.float32)

    def mee(
        self,
        errors: jax.Array,
        where: jax.Array | None,
        axis_name: str | None = None,
        weights: ObjectiveWeights | None = None,
    ) -> jax.Array:
        """The configured MEE term of (..., K, D) chunk errors, (..., T, K, D) for "window" (for "mse", T-MEE,
        as a diagnostic); ``weights``' σ and σ_w in place of this objective's, when given."""
        samples, mask = error_samples(errors, where, granularity=self.granularity)
        sigma = self.sigma if weights is None else weights.sigma
        if self.loss == "variance":
            return variance_penalty(samples, sigma=sigma, where=mask, axis_name=axis_name)
        if self.loss in ("mse", "tmee"):
            return tmee(samples, sigma=sigma, where=mask, axis_name=axis_name)
        if self.adaptive_sigma_w:
            sigma_w = ADAPTIVE
        else:
            sigma_w = self.sigma_w if weights is None else weights.sigma_w
        return MEE_LOSSES[self.loss](
            samples, sigma=sigma, sigma_w=sigma_w, where=mask, axis_name=axis_name
        )

    def __call__(
        self,
        errors: jax.Array,
        where: jax.Array | None,
        *,
        step: jax.Array | int,
        total_steps: int,
        axis_name: str | None = None,
        weights: ObjectiveWeights | None = None,
        base_scale: jax.Array | float = 1.0,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Total loss and its terms for (..., K, D) chunk errors with (..., K) mask at training ``step``.

        Args:
          errors: (..., K, D) chunk errors ((..., T, K, D), as every policy returns them, for granularity
            "window"). where: (..., K) bool mask of valid steps, or None for all.
          step: the training step (may be traced; under ``pmap``/``shard_map`` it must be replicated, as a
            train state's step is, so that every device takes the same branch of the MEE term's ``lax.cond``).
          total_steps: the number of training steps of the schedule.
          axis_name: compute every term over the global batch of this ``pmap``/``shard_map`` axis.
          weights: α, σ, σ_w and the switch step to use in place of this objective's (traced arrays, one
            population member's); None: this objective's own, compiled in as constants.
          base_scale: the base loss's weight (the measured r of ``match_gradient_scale``; 1 otherwise).

        Returns:
          (total, terms): scalars in :func:`_compute_dtype` of ``errors``; terms holds "loss" (the total),
          "mse", "mee" and "mee_weight". "mee" is the MEE value where its weight is > 0 and 0 where it is not
          evaluated (the warm-up, ``loss="mse"``, ``alpha=0``, ``match_gradient_scale``). With a base loss
          other than MSE, "base" holds it ("mse" stays the MSE, for comparison across arms); with
          ``match_gradient_scale``, "base_scale" holds the weight.
        """
        squared = mse(errors, jnp.zeros_like(errors), where=where, axis_name=axis_name)
        weight = self.mee_weight(step, total_steps, weights)
        extra = {}
        if self.base_loss != "mse":
            extra["base"] = self.base(errors, where, axis_name)
        fitted = extra.get("base", squared)
        if self.match_gradient_scale:
            weight = jnp.zeros((), jnp.float32)
            extra["base_scale"] = jnp.asarray(base_scale, jnp.float32)
        # A zero typed like the MEE value: under shard_map, varying over the axes the errors vary over.
        skipped = jnp.zeros_like(errors, squared.dtype, shape=())
        alpha = self.alpha if weights is None else weights.alpha
        if self.loss == "mse" or (isinstance(alpha, (int, float)) and alpha == 0) or self.match_gradient_scale:
            mee_term = skipped
        elif weights is None:
            # Under pmap/shard_map every device takes the same branch: the step is replicated.
            mee_term = jax.lax.cond(weight > 0, lambda: self.mee(errors, where, axis_name), lambda: skipped)
        else:
            # A population member's: the branch is chosen by the step alone, so that members sharing their switch
            # step skip the MEE term together during the warm-up under vmap (a predicate that varies over the
            # members would turn the cond into a select computing it at every step); a member with α = 0 then
            # keeps the skipped value.
            started = jnp.asarray(step) >= weights.switch_step
            mee_term = jax.lax.cond(started, lambda: self.mee(errors, where, axis_name, weights), lambda: skipped)
            mee_term = jnp.where(weight > 0, mee_term, skipped)
        total = base_scale * fitted + weight * mee_term
        return total, {"loss": total, "mse": squared, "mee": mee_term, "mee_weight": weight, **extra}
