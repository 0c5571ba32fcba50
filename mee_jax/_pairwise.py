"""Log of a weighted sum of Gaussian kernels over all pairs of two point sets, dense or blockwise.

Every MEE objective in :mod:`mee_jax.losses` is one instance of

    L(x, y, a, b, σ) = log Σ_ij exp(a_i + b_j − ‖x_i − y_j‖² / 2σ²),

with x: (N, D), y: (M, D), and log-weights a: (N,), b: (M,) (−inf drops a point). Two evaluations:

* ``dense``: builds the (N, M) logit matrix and lets JAX differentiate it. Exact, simple, O(N·M) memory: the
  reference the streamed form is tested against.
* ``blockwise``: streams over row blocks of x; the value keeps one (block, M) matrix alive at a time, and a
  custom VJP recomputes the blocks in the backward pass instead of storing them, so value and gradient need
  O(block·M + (N + M)·D) memory. This is what makes N = 10⁶ errors fit on one GPU.

``auto`` (the default) is the streamed form at every size, in one block while N·M ≤ 2²²: its analytic gradient
(two matrix products with the pair weights) is several times faster than autodiff through the (N, M, D) differences
of the dense form even where everything fits (``bench/losses.py``), and it is the same sum.

The gradient used by the custom VJP, with P_ij = exp(a_i + b_j − d_ij/2σ² − L) (the pair weights, Σ P = 1),
r = P·1 and c = Pᵀ·1:

    ∂L/∂x_i = −(r_i x_i − (P y)_i) / σ²      ∂L/∂y_j = −(c_j y_j − (Pᵀ x)_j) / σ²
    ∂L/∂a_i = r_i                             ∂L/∂b_j = c_j          ∂L/∂σ = Σ_ij P_ij d_ij / σ³

Squared distances are formed as Σ_d (x_id − y_jd)², not ‖x‖² + ‖y‖² − 2x·y, so that nearby points far from the
origin do not lose their distance to cancellation.
"""

from __future__ import annotations

import functools
from typing import Literal

import jax
import jax.numpy as jnp

Method = Literal["auto", "dense", "blockwise"]

# Pairs held in memory at once by the blockwise form (rows × columns of one logit block): 2²² float32 = 16 MiB.
_PAIRS_PER_BLOCK = 1 << 22

_HIGHEST = jax.lax.Precision.HIGHEST


def safe_logsumexp(logits: jax.Array, axis=None) -> jax.Array:
    """``logsumexp`` that returns −inf (with zero gradient, not NaN) when every entry is −inf."""
    peak = jnp.max(logits, axis=axis, keepdims=True)
    peak = jax.lax.stop_gradient(jnp.where(jnp.isfinite(peak), peak, 0.0))
    total = jnp.sum(jnp.exp(logits - peak), axis=axis, keepdims=True)
    positive = total > 0
    result = jnp.where(positive, jnp.log(jnp.where(positive, total, 1.0)) + peak, -jnp.inf)
    return jnp.squeeze(result, axis=axis) if axis is not None else jnp.squeeze(result)


def _block_logits(x_block, y, a_block, b, sigma):
    """Logits a_i + b_j − ‖x_i − y_j‖²/2σ² and squared distances of one row block: (R, M) each."""
    sq_dist = jnp.sum(jnp.square(x_block[:, None, :] - y[None, :, :]), axis=-1)
    return a_block[:, None] + b[None, :] - sq_dist / (2.0 * jnp.square(sigma)), sq_dist


def _dense(x, y, a, b, sigma):
    logits, _ = _block_logits(x, y, a, b, sigma)
    return safe_logsumexp(logits)


def _row_blocks(x, a, block_rows):
    """Pads x, a to a multiple of ``block_rows`` (padding rows get a = −inf) and splits them into blocks."""
    n, dim = x.shape
    num_blocks = -(-n // block_rows)
    pad = num_blocks * block_rows - n
    x_blocks = jnp.pad(x, ((0, pad), (0, 0))).reshape(num_blocks, block_rows, dim)
    a_blocks = jnp.pad(a, (0, pad), constant_values=-jnp.inf).reshape(num_blocks, block_rows)
    return x_blocks, a_blocks


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _blockwise(x, y, a, b, sigma, block_rows):
    value, _ = _blockwise_fwd(x, y, a, b, sigma, block_rows)
    return value


def _blockwise_fwd(x, y, a, b, sigma, block_rows):
    x_blocks, a_blocks = _row_blocks(x, a, block_rows)

    def row_block_lse(block):
        x_block, a_block = block
        logits, _ = _block_logits(x_block, y, a_block, b, sigma)
        return safe_logsumexp(logits, axis=1)

    row_lse = jax.lax.map(row_block_lse, (x_blocks, a_blocks))
    value = safe_logsumexp(row_lse.reshape(-1))
    return value, (x, y, a, b, sigma, value)


def _blockwise_bwd(block_rows, residuals, cotangent):
    x, y, a, b, sigma, value = residuals
    n = x.shape[0]
    x_blocks, a_blocks = _row_blocks(x, a, block_rows)
    finite_value = jnp.where(jnp.isfinite(value), value, 0.0)

    def accumulate(carry, block):
        col_sum, pt_x, weighted_sq_dist = carry
        x_block, a_block = block
        logits, sq_dist = _block_logits(x_block, y, a_block, b, sigma)
        pair_weights = jnp.exp(logits - finite_value)  # (R, M)
        row_sum = jnp.sum(pair_weights, axis=1)
        p_y = jnp.matmul(pair_weights, y, precision=_HIGHEST)
        carry = (
            col_sum + jnp.sum(pair_weights, axis=0),
            pt_x + jnp.matmul(pair_weights.T, x_block, precision=_HIGHEST),
            weighted_sq_dist + jnp.sum(pair_weights * sq_dist),
        )
        return carry, (row_sum, p_y)

    # Zeros derived from the inputs, so that inside shard_map they vary over the same mesh axes as the
    # accumulated sums (scan demands equal carry types).
    zeros = (jnp.zeros_like(y[:, 0]), jnp.zeros_like(y), jnp.zeros_like(x[0, 0]))
    (col_sum, pt_x, weighted_sq_dist), (row_sum, p_y) = jax.lax.scan(
        accumulate, zeros, (x_blocks, a_blocks)
    )
    row_sum = row_sum.reshape(-1)[:n]
    p_y = p_y.reshape(-1, x.shape[1])[:n]
    inv_var = 1.0 / jnp.square(sigma)
    grad_x = -(row_sum[:, None] * x - p_y) * inv_var
    grad_y = -(col_sum[:, None] * y - pt_x) * inv_var
    grad_sigma = weighted_sq_dist / sigma**3
    return tuple(cotangent * g for g in (grad_x, grad_y, row_sum, col_sum, grad_sigma))


_blockwise.defvjp(_blockwise_fwd, _blockwise_bwd)


def resolve_method(method: Method) -> Literal["dense", "blockwise"]:
    """The evaluation a ``method`` names: ``auto`` is the streamed form (module docstring)."""
    if method not in ("auto", "dense", "blockwise"):
        raise ValueError(f"method must be 'auto', 'dense' or 'blockwise', got {method!r}")
    return "blockwise" if method == "auto" else method


def log_kernel_sum(
    x: jax.Array,
    y: jax.Array,
    log_weight_x: jax.Array,
    log_weight_y: jax.Array,
    sigma: jax.Array | float,
    *,
    method: Method = "auto",
    block_rows: int | None = None,
) -> jax.Array:
    """log Σ_ij exp(log_weight_x_i + log_weight_y_j − ‖x_i − y_j‖² / 2σ²).

    Args:
      x: (N, D) points. y: (M, D) points (pass the same array twice for a self-sum).
      log_weight_x: (N,) log-weights, −inf drops a point. log_weight_y: (M,) likewise.
      sigma: kernel bandwidth, > 0.
      method: "dense" (autodiff, the reference), "blockwise", or "auto" (= "blockwise"; one block while
        N·M ≤ 2²²).
      block_rows: rows of x per block for the blockwise form, ≥ 1 (default: about 2²² pairs per block).

    Returns:
      A scalar; −inf if every pair is dropped.

    Raises:
      ValueError: for ``block_rows`` ≤ 0 (whatever the method) or an unknown ``method``.
    """
    if block_rows is not None and block_rows <= 0:
        raise ValueError(f"block_rows must be >= 1, got {block_rows!r}")
    sigma = jnp.asarray(sigma, x.dtype)
    if resolve_method(method) == "dense":
        return _dense(x, y, log_weight_x, log_weight_y, sigma)
    if block_rows is None:
        block_rows = max(1, min(x.shape[0], _PAIRS_PER_BLOCK // max(1, y.shape[0])))
    # Inside shard_map the points vary over the mesh axes and a scalar σ does not; the custom VJP's cotangent of σ
    # is computed from the points, so σ is given their type first (a no-op outside shard_map).
    sigma = sigma + jnp.zeros_like(x[0, 0])
    return _blockwise(x, y, log_weight_x, log_weight_y, sigma, int(block_rows))
