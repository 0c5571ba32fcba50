"""Log of a weighted sum of Gaussian kernels over all pairs of two point sets, dense or streamed.

Every MEE objective in :mod:`mee_jax.losses` is one instance of

    L(x, y, a, b, σ) = log Σ_ij exp(a_i + b_j − ‖x_i − y_j‖² / 2σ²),

with x: (N, D), y: (M, D), and log-weights a: (N,), b: (M,) (−inf drops a point). Evaluations:

* ``dense``: builds the (N, M) logit matrix and lets JAX differentiate it. Exact, simple, O(N·M) memory: the
  reference the streamed forms are tested against.
* ``blockwise``: streams over row blocks of x; the value keeps one (block, M) matrix alive at a time, and a
  custom VJP recomputes the blocks in the backward pass instead of storing them, so value and gradient need
  O(block·M + (N + M)·D) memory. This is what makes N = 10⁶ errors fit on one GPU. Squared distances are
  Σ_d (x_id − y_jd)², exact to rounding at every distance; for D ≤ ``_UNROLL_MAX_DIM`` the sum runs over D outside
  the (block, M) plane (one subtract and multiply-add per pair and dimension, vectorised along M), which on a CPU
  was 4–6× faster than reducing a (block, M, D) broadcast over its short last axis (``bench/losses.py``).
* ``gram``: the same streaming and custom VJP, with squared distances from the Gram form
  ‖x_i‖² + ‖y_j‖² − 2 x_iᵀy_j, one matrix product per block (clamped at ≥ 0). As fast as ``blockwise`` at D = 7
  and faster as D grows (the product beats the difference loop), but a logit carries an absolute rounding error
  of up to a few ε·(‖x_i‖² + ‖y_j‖²)/2σ² (x, y centred, below): about 1.1·ε·K measured at K = max‖x‖²/2σ² ≈ 112,
  where the difference form is exact to rounding of the distance itself.
* ``auto`` (the default): ``blockwise`` for D ≤ ``_GRAM_MIN_DIM``; above it ``gram`` where its error is negligible
  and ``blockwise`` elsewhere, decided at run time (``jax.lax.cond``, jit-safe): ``gram`` while
  ε · max‖x̃‖²/2σ² ≤ ``_GRAM_TOLERANCE`` = 2⁻¹⁸ over the kept centred points x̃, ỹ (in float32: every kept point
  within 8σ of the centre; its logits then off by ≲ 10⁻⁵; in float64 within ~2·10⁵σ). Under ``vmap`` with batched
  points the condition becomes a select that evaluates both forms.

Both streamed forms first centre the points: the sum depends only on differences, so x and y are both shifted by
a centre c (dropped points, whatever they hold, count neither in c nor anywhere else: they are set to 0). c is the
kept point of x and y nearest the origin, which no outlier can move: ‖c‖ ≤ ‖x_i‖ for every kept point, so
‖x_i − c‖ ≤ 2‖x_i‖ (the float32 mean, the centre before, moved by 10⁸/N for one kept error of 10⁸ and took every
other point's precision with it: T-MEE 1.9542 for the float64 1.951714 of 64×7 errors). Centring makes the Gram
form's ‖x̃‖² the spread of the data, not its offset, and removes the cancellation of r_i x_i − (P y)_i in the
gradient of data far from the origin; c is a constant of the gradient (L is invariant to a common shift, so its
derivative through c is exactly 0).

The gradient used by the custom VJPs, with P_ij = exp(a_i + b_j − d_ij/2σ² − L) (the pair weights, Σ P = 1),
r = P·1 and c = Pᵀ·1:

    ∂L/∂x_i = −Σ_j P_ij (x_i − y_j) / σ²     ∂L/∂y_j = Σ_i P_ij (x_i − y_j) / σ²
    ∂L/∂a_i = r_i                             ∂L/∂b_j = c_j          ∂L/∂σ = Σ_ij P_ij d_ij / σ³

The Gram form, and the difference form while every kept centred point lies within ``_PRODUCT_RADIUS`` = 64σ of c
(``products_are_exact``, a ``lax.cond`` in the backward pass), take the pulls as r_i x_i − (P y)_i and
c_j y_j − (Pᵀ x)_j, with r and c from the same matrix products, P·[y, 1] and Pᵀ·[x, 1]. That leaves cancellation
noise of order ε·r_i‖x_i‖ where the true gradient is ~0: at most ε·64 of the gradient's natural scale r_i/σ inside
the radius, but unbounded beyond it (an isolated error of 10³⁰, whose gradient is exactly 0, got 10²⁰: under
jit on a CPU the difference came out as r_i x_i's rounding error, though P y and r x stored alone were equal, as a
fused multiply-add of the two would give). Beyond the radius
the difference form sums P_ij (x_i − y_j) over the pairs instead: exact to rounding, about 2× slower on a CPU. A
pair beyond float32's range (d = inf, P = 0) adds 0 to Σ P d, not 0 · inf. The Gram form takes Σ P d from the
products too: Σ_i r_i‖x_i‖² + Σ_j c_j‖y_j‖² − 2 Σ_i x_iᵀ(P y)_i, which is off by ~ε·Σ_i r_i‖x_i‖² (a large
relative error of ∂L/∂σ where Σ P d is itself tiny, as when every pair but the self-pairs underflows).

Block size: about 2²⁶ pairs per block on an accelerator; on a CPU about 2¹⁸ (a (block, M) float32 matrix of
1 MiB stays in a core's cache; 2²² pairs was 1.4–2× slower there), in 32 to 128 rows (N = 512 in one block of 512
rows was ~1.3× slower than in blocks of 128, N = 32,768 in blocks of 8 rows ~1.2× slower than of 32; measured on the
shared 2-core CPU, so these are coarse optima). On an H100, blocks of 2²⁶ pairs took the value and gradient 2.0×,
1.2× and 2.2× faster than blocks of 2²² at N = 3,200, 12,800 and 10⁶ (``bench/results/losses_gpu.md``); 2²⁸
pairs ran out of memory at N = 65,536.
"""

from __future__ import annotations

import functools
from typing import Literal

import jax
import jax.numpy as jnp

Method = Literal["auto", "dense", "blockwise", "gram"]
METHODS: tuple[str, ...] = ("auto", "dense", "blockwise", "gram")

# Pairs held in memory at once by a streamed form (rows × columns of one logit block): 2²⁶ float32 = 256 MiB on an
# accelerator; on a CPU about 2¹⁸ (1 MiB, which stays in a core's cache), in 32 to 128 rows (module docstring).
_PAIRS_PER_BLOCK = 1 << 26
_PAIRS_PER_BLOCK_CPU = 1 << 18
_ROWS_PER_BLOCK_CPU = (32, 128)

# The difference form sums over D outside the (block, M) plane up to this D (one fused loop per block; beyond it
# the unrolled sum grows the program and was slower than reducing over the last axis: 6× at D = 700).
_UNROLL_MAX_DIM = 64

# ``auto`` considers the Gram form above this D (no faster than the difference form at D = 7, 1.4× at D = 28).
_GRAM_MIN_DIM = 16

# ``auto`` uses the Gram form while ε · max‖x̃‖²/2σ² ≤ this (x̃ the centred kept points): in float32, every kept
# point within 8σ of the centre (2⁻¹⁸ / 2⁻²³ = 32 = 8²/2).
_GRAM_TOLERANCE = 2.0**-18

# The difference form's backward pass takes its pulls from matrix products while every kept centred point lies
# within this many σ of the centre: their cancellation noise is then ≤ ε·64 (2⁻¹⁷) of the gradient's natural
# scale r_i/σ; beyond it, from the pairs' differences, exact but about 2× slower on a CPU (module docstring).
_PRODUCT_RADIUS = 64.0

_HIGHEST = jax.lax.Precision.HIGHEST


def safe_logsumexp(logits: jax.Array, axis=None) -> jax.Array:
    """``logsumexp`` that returns −inf (with zero gradient, not NaN) when every entry is −inf."""
    peak = jnp.max(logits, axis=axis, keepdims=True)
    peak = jax.lax.stop_gradient(jnp.where(jnp.isfinite(peak), peak, 0.0))
    total = jnp.sum(jnp.exp(logits - peak), axis=axis, keepdims=True)
    positive = total > 0
    result = jnp.where(positive, jnp.log(jnp.where(positive, total, 1.0)) + peak, -jnp.inf)
    return jnp.squeeze(result, axis=axis) if axis is not None else jnp.squeeze(result)


def _squared_distances(x_block, y, y_t):
    """‖x_i − y_j‖² of one row block, (R, M), as Σ_d (x_id − y_jd)²; ``y_t`` is yᵀ, (D, M)."""
    dim = x_block.shape[1]
    if dim > _UNROLL_MAX_DIM:
        return jnp.sum(jnp.square(x_block[:, None, :] - y[None, :, :]), axis=-1)
    sq_dist = jnp.square(x_block[:, :1] - y_t[None, 0])
    for d in range(1, dim):
        sq_dist = sq_dist + jnp.square(x_block[:, d : d + 1] - y_t[None, d])
    return sq_dist


def _block_logits(x_block, y, a_block, b, sigma, y_t=None):
    """Logits a_i + b_j − ‖x_i − y_j‖²/2σ² and squared distances of one row block: (R, M) each."""
    sq_dist = _squared_distances(x_block, y, y.T if y_t is None else y_t)
    return a_block[:, None] + b[None, :] - sq_dist / (2.0 * jnp.square(sigma)), sq_dist


def _dense(x, y, a, b, sigma):
    """The reference: autodiff through the (N, M, D) differences, as written.

    A pair beyond float32's range (d = inf, weight 0) gets logit −inf through a finite stand-in, so that its
    share of ∂L/∂σ is 0 rather than 0 · inf = NaN."""
    sq_dist = jnp.sum(jnp.square(x[:, None, :] - y[None, :, :]), axis=-1)
    in_range = jnp.isfinite(sq_dist)
    finite_sq_dist = jnp.where(in_range, sq_dist, 0.0)
    kernel_logits = jnp.where(in_range, -finite_sq_dist / (2.0 * jnp.square(sigma)), -jnp.inf)
    return safe_logsumexp(a[:, None] + b[None, :] + kernel_logits)


# ---------------------------------------------------------------------------------------------------------
# the streamed forms: one custom VJP, two ways of forming a block's logits


def _gram_block_logits(scaled_x_block, shifted_a_block, a_block, y, shifted_b, b):
    """a_i + b_j − max(‖x_i‖² + ‖y_j‖² − 2 x_iᵀy_j, 0)/2σ² of one row block, (R, M), from x/σ², a − ‖x‖²/2σ² and
    b − ‖y‖²/2σ²: the clamp at d ≥ 0 is the logit's bound a_i + b_j."""
    cross = jnp.matmul(scaled_x_block, y.T, precision=_HIGHEST)  # x_iᵀy_j / σ²
    logits = shifted_a_block[:, None] + shifted_b[None, :] + cross
    return jnp.minimum(logits, a_block[:, None] + b[None, :])


def _form_operands(form, x, y, a, b, sigma):
    """(row operands, split into row blocks with x; column context) of a form's block logits."""
    if form == "gram":
        inv_var = 1.0 / jnp.square(sigma)
        shifted_a = a - 0.5 * inv_var * jnp.sum(jnp.square(x), axis=1)
        shifted_b = b - 0.5 * inv_var * jnp.sum(jnp.square(y), axis=1)
        return (x * inv_var, shifted_a, a), (y, shifted_b, b)
    return (x, a), (y, y.T, b, sigma)


def _form_block_logits(form, rows, context):
    """A row block's (R, M) logits, and for the difference form its squared distances (None for the Gram form,
    whose Σ P d comes from the matrix products)."""
    if form == "gram":
        return _gram_block_logits(*rows, *context), None
    (x_block, a_block), (y, y_t, b, sigma) = rows, context
    return _block_logits(x_block, y, a_block, b, sigma, y_t)


def _split_rows(rows, block_rows):
    """Row operands (each (N, ...)) → (num_blocks, block_rows, ...), padded with zeros and log-weights −inf."""
    n = rows[0].shape[0]
    pad = -(-n // block_rows) * block_rows - n

    def split(operand, fill):
        widths = ((0, pad),) + ((0, 0),) * (operand.ndim - 1)
        return jnp.pad(operand, widths, constant_values=fill).reshape(-1, block_rows, *operand.shape[1:])

    # x (or x/σ²) pads with 0; every 1-D row operand is a log-weight (a − ‖x‖²/2σ², a) and pads with −inf.
    return tuple(split(operand, 0.0 if operand.ndim == 2 else -jnp.inf) for operand in rows)


def _with_ones(points):
    """(n, D) → (n, D + 1) with a last column of ones: P·[y, 1] gives P·y and the row sums in one product."""
    return jnp.concatenate([points, jnp.ones_like(points[:, :1])], axis=1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _streamed(x, y, a, b, sigma, block_rows, form):
    value, _ = _streamed_fwd(x, y, a, b, sigma, block_rows, form)
    return value


def _streamed_fwd(x, y, a, b, sigma, block_rows, form):
    rows, context = _form_operands(form, x, y, a, b, sigma)

    def row_block_lse(row_block):
        logits, _ = _form_block_logits(form, row_block, context)
        return safe_logsumexp(logits, axis=1)

    value = safe_logsumexp(jax.lax.map(row_block_lse, _split_rows(rows, block_rows)).reshape(-1))
    return value, (x, y, a, b, sigma, value)


def _weighted_differences(x_block, y, y_t, pair_weights):
    """Σ_j P_ij (x_i − y_j) of one row block, (R, D), and Σ_i P_ij (x_i − y_j), (M, D), from its (R, M) pair
    weights P: the difference form's gradient without the cancellation of r_i x_i − (P y)_i (module docstring)."""
    dim = x_block.shape[1]
    if dim > _UNROLL_MAX_DIM:
        weighted = pair_weights[:, :, None] * (x_block[:, None, :] - y[None, :, :])
        return jnp.sum(weighted, axis=1), jnp.sum(weighted, axis=0)
    row_terms, column_terms = [], []
    for d in range(dim):
        weighted = pair_weights * (x_block[:, d : d + 1] - y_t[None, d])
        row_terms.append(jnp.sum(weighted, axis=1))
        column_terms.append(jnp.sum(weighted, axis=0))
    return jnp.stack(row_terms, axis=1), jnp.stack(column_terms, axis=1)


def products_are_exact(x: jax.Array, y: jax.Array, sigma: jax.Array) -> jax.Array:
    """Whether the difference form's backward pass may take its pulls from matrix products: every one of the
    centred, masked points x, y within ``_PRODUCT_RADIUS``·σ of the centre (a traced bool; module docstring)."""
    spread = jnp.maximum(jnp.max(jnp.sum(jnp.square(x), axis=1)), jnp.max(jnp.sum(jnp.square(y), axis=1)))
    return spread <= jnp.square(_PRODUCT_RADIUS * sigma)


def _backward(block_rows, form, pulls, residuals):
    """∂L/∂(x, y, a, b, σ), the pulls Σ_j P_ij (x_i − y_j) and Σ_i P_ij (x_i − y_j) taken from matrix products
    (``pulls="products"``: r_i x_i − (P y)_i) or summed over the pairs' differences (``"differences"``)."""
    x, y, a, b, sigma, value = residuals
    n, dim = x.shape
    rows, context = _form_operands(form, x, y, a, b, sigma)
    finite_value = jnp.where(jnp.isfinite(value), value, 0.0)
    y_ones, y_t = _with_ones(y), y.T

    def accumulate(carry, block):
        column_carry, weighted_sq_dist = carry
        x_block, row_block = block
        logits, sq_dist = _form_block_logits(form, row_block, context)
        pair_weights = jnp.exp(logits - finite_value)  # (R, M)
        if sq_dist is not None:  # a pair beyond float32's range has d = inf and P = 0: its P·d is 0, not NaN
            weighted_sq_dist = weighted_sq_dist + jnp.sum(jnp.where(pair_weights > 0, pair_weights * sq_dist, 0.0))
        if pulls == "products":  # P·[y, 1] and Pᵀ·[x, 1], one matrix product each
            column_carry = column_carry + jnp.matmul(pair_weights.T, _with_ones(x_block), precision=_HIGHEST)
            return (column_carry, weighted_sq_dist), jnp.matmul(pair_weights, y_ones, precision=_HIGHEST)
        row_pull, column_pull = _weighted_differences(x_block, y, y_t, pair_weights)
        column_carry = column_carry + jnp.concatenate([column_pull, jnp.sum(pair_weights, axis=0)[:, None]], 1)
        row_out = jnp.concatenate([row_pull, jnp.sum(pair_weights, axis=1)[:, None]], 1)
        return (column_carry, weighted_sq_dist), row_out

    # Zeros derived from the inputs, so that inside shard_map they vary over the same mesh axes as the
    # accumulated sums (scan demands equal carry types).
    zeros = (jnp.zeros_like(y_ones), jnp.zeros_like(x[0, 0]))
    x_blocks = _split_rows((x,), block_rows)[0]
    (column_carry, weighted_sq_dist), row_out = jax.lax.scan(
        accumulate, zeros, (x_blocks, _split_rows(rows, block_rows))
    )
    row_out = row_out.reshape(-1, dim + 1)[:n]
    row_sum, col_sum = row_out[:, dim], column_carry[:, dim]
    inv_var = 1.0 / jnp.square(sigma)
    if pulls == "products":
        p_y, pt_x = row_out[:, :dim], column_carry[:, :dim]
        grad_x = -(row_sum[:, None] * x - p_y) * inv_var
        grad_y = -(col_sum[:, None] * y - pt_x) * inv_var
    else:
        grad_x = -row_out[:, :dim] * inv_var
        grad_y = column_carry[:, :dim] * inv_var
    if form == "gram":
        # Σ_ij P_ij d_ij = Σ_i r_i‖x_i‖² + Σ_j c_j‖y_j‖² − 2 Σ_i x_iᵀ(P y)_i, clamped at ≥ 0 like d.
        weighted_sq_dist = jnp.maximum(
            jnp.sum(row_sum * jnp.sum(jnp.square(x), axis=1))
            + jnp.sum(col_sum * jnp.sum(jnp.square(y), axis=1))
            - 2.0 * jnp.sum(x * p_y),
            0.0,
        )
    return grad_x, grad_y, row_sum, col_sum, weighted_sq_dist / sigma**3


def _streamed_bwd(block_rows, form, residuals, cotangent):
    if form == "gram":
        grads = _backward(block_rows, form, "products", residuals)
    else:
        x, y, sigma = residuals[0], residuals[1], residuals[4]
        grads = jax.lax.cond(
            products_are_exact(x, y, sigma),
            lambda res: _backward(block_rows, form, "products", res),
            lambda res: _backward(block_rows, form, "differences", res),
            residuals,
        )
    return tuple(cotangent * g for g in grads)


_streamed.defvjp(_streamed_fwd, _streamed_bwd)


def _blockwise(x, y, a, b, sigma, block_rows):
    return _streamed(x, y, a, b, sigma, block_rows, "difference")


def _gram(x, y, a, b, sigma, block_rows):
    # Re-centred on the mean: the Gram form's rounding grows with ‖x̃‖², which the nearest point's centre can
    # double. Where ``auto`` takes this form every kept point is within 8σ, so no outlier can move the mean.
    x, y = _centred(x, y, a, b, centre="mean")
    return _streamed(x, y, a, b, sigma, block_rows, "gram")


# ---------------------------------------------------------------------------------------------------------
# the entry point


def _nearest_kept_point(points: jax.Array, keep: jax.Array) -> jax.Array:
    """(D,) the kept row of (n, D) ``points`` (``keep``: (n,) bool) nearest the origin; 0 where none is kept.

    As the centre c of the points this costs one pass over them (a median's sort cost more than the kernel sum
    itself on a CPU: 24 ms at n = 3,200), and no outlier can move it: ‖c‖ ≤ ‖x_i‖ for every kept x_i, so
    ‖x_i − c‖ ≤ 2‖x_i‖ and centring costs no point more than one bit of its own precision."""
    sq_norms = jnp.where(keep, jnp.sum(jnp.square(points), axis=1), jnp.inf)
    nearest = points[jnp.argmin(sq_norms)]
    return jnp.where(jnp.any(keep), nearest, jnp.zeros_like(nearest))


def _kept_mean(points: jax.Array, keep: jax.Array) -> jax.Array:
    """(D,) mean of the kept rows of (n, D) ``points``; 0 where none is kept."""
    kept = jnp.where(keep[:, None], points, jnp.zeros_like(points))
    return jnp.sum(kept, axis=0) / jnp.maximum(jnp.sum(keep, dtype=points.dtype), 1)


def _centred(x, y, log_weight_x, log_weight_y, centre: str = "nearest"):
    """x and y shifted by the kept point (log-weight > −inf) of x and y together nearest the origin, dropped
    points set to 0.

    Not the mean: one kept outlier of 10⁸ moves a float32 mean by 10⁸/N, and every other point's offset from
    such a centre keeps only ~ε·10⁸/N of absolute precision (at 10¹² none of an error of 0.3), while the nearest
    point stays with the bulk of the points whatever an outlier holds (:func:`_nearest_kept_point`). The shift
    carries no gradient: the kernel sum is invariant to a common shift of x and y, so its derivative through the
    shift is exactly 0, and a dropped point's values reach neither the shift nor anything else."""
    keep_x, keep_y = log_weight_x > -jnp.inf, log_weight_y > -jnp.inf
    pick = _nearest_kept_point if centre == "nearest" else _kept_mean
    if x is y:  # a self-sum: one pass over the points kept on either side
        centre = pick(x, keep_x | keep_y)
    else:
        centre = pick(jnp.concatenate([x, y], axis=0), jnp.concatenate([keep_x, keep_y], axis=0))
    centre = jax.lax.stop_gradient(centre)
    # The centre is rounded to one bit less than its dtype holds (any shift will do). Without an op between them,
    # XLA may fuse the centre's computation into each consumer of x − c, and the CPU backend may contract an
    # arithmetic op and the subtraction into a fused multiply-add in one fusion and not in another: x and y of a
    # self-sum then differed by a rounding, and a point's distance to itself was ~ε·|x| instead of 0 (not small
    # against a tiny σ). A rounded centre makes x − c one correctly rounded subtraction wherever it is fused.
    finfo = jnp.finfo(x.dtype)
    centre = jax.lax.reduce_precision(centre, exponent_bits=finfo.nexp, mantissa_bits=finfo.nmant - 1)
    x = jnp.where(keep_x[:, None], x - centre, jnp.zeros_like(x))
    y = jnp.where(keep_y[:, None], y - centre, jnp.zeros_like(y))
    return x, y


def gram_is_exact(x: jax.Array, y: jax.Array, sigma: jax.Array) -> jax.Array:
    """Whether ``auto`` takes the Gram form for centred, masked points x, y: ε · max‖·‖²/2σ² ≤ ``_GRAM_TOLERANCE``
    (a traced bool; module docstring)."""
    spread = jnp.maximum(jnp.max(jnp.sum(jnp.square(x), axis=1)), jnp.max(jnp.sum(jnp.square(y), axis=1)))
    return jnp.finfo(x.dtype).eps * spread / (2.0 * jnp.square(sigma)) <= _GRAM_TOLERANCE


def resolve_method(method: Method) -> Method:
    """Checks a ``method`` name and returns it."""
    if method not in METHODS:
        raise ValueError(f"method must be 'auto', 'dense', 'blockwise' or 'gram', got {method!r}")
    return method


def default_block_rows(n: int, m: int) -> int:
    """Rows of x per block for N × M pairs: about 2²⁶ pairs per block; on a CPU about 2¹⁸, in 32 to 128 rows."""
    if jax.default_backend() == "cpu":
        fewest, most = _ROWS_PER_BLOCK_CPU
        return max(1, min(n, most, max(fewest, _PAIRS_PER_BLOCK_CPU // max(1, m))))
    return max(1, min(n, _PAIRS_PER_BLOCK // max(1, m)))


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
      method: "dense" (autodiff, the reference), "blockwise" (streamed differences), "gram" (streamed Gram form),
        or "auto" (the default: "blockwise" for D ≤ 16; above, "gram" while every kept point lies within 8σ of
        their centre in float32, else "blockwise"; module docstring).
      block_rows: rows of x per block for the streamed forms, ≥ 1 (default: :func:`default_block_rows`).

    Returns:
      A scalar; −inf if every pair is dropped.

    Raises:
      ValueError: for ``block_rows`` ≤ 0 (whatever the method) or an unknown ``method``.
    """
    if block_rows is not None and block_rows <= 0:
        raise ValueError(f"block_rows must be >= 1, got {block_rows!r}")
    method = resolve_method(method)
    sigma = jnp.asarray(sigma, x.dtype)
    if method == "dense":
        return _dense(x, y, log_weight_x, log_weight_y, sigma)
    if block_rows is None:
        block_rows = default_block_rows(x.shape[0], y.shape[0])
    block_rows = min(int(block_rows), x.shape[0])  # more rows than points would only pad
    # Inside shard_map the points vary over the mesh axes and a scalar σ does not; the custom VJP's cotangent of σ
    # is computed from the points, so σ is given their type first (a no-op outside shard_map).
    sigma = sigma + jnp.zeros_like(x[0, 0])
    x, y = _centred(x, y, log_weight_x, log_weight_y)
    operands = (x, y, log_weight_x, log_weight_y, sigma)
    if method == "blockwise" or (method == "auto" and x.shape[1] <= _GRAM_MIN_DIM):
        return _blockwise(*operands, block_rows)
    if method == "gram":
        return _gram(*operands, block_rows)
    return jax.lax.cond(
        gram_is_exact(*_centred(x, y, log_weight_x, log_weight_y, centre="mean"), sigma),  # the Gram form's frame
        lambda *ops: _gram(*ops, block_rows),
        lambda *ops: _blockwise(*ops, block_rows),
        *operands,
    )
