"""Diagnostics of an error set for monitoring and analysing MEE training (paper Section 4.3).

* :func:`renyi_entropy` — quadratic Rényi entropy of the Parzen density estimate of the errors (in nats).
* :func:`information_potential` — Z = Σ_ij k_ij, so that T-MEE = −log(Z / N²).
* :func:`mee_force` — the per-sample force F_i = −∇_{e_i} T-MEE of Proposition 1.
* :func:`coupling_ratio` — R_B of Proposition 4 for a majority group A and a minority group B.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from mee_jax import _pairwise, losses


@functools.partial(jax.jit, static_argnames=("method",))
def renyi_entropy(
    errors: jax.Array,
    *,
    sigma: float = 0.5,
    where: jax.Array | None = None,
    method: _pairwise.Method = "auto",
) -> jax.Array:
    """H₂ = −log ∫ p̂(e)² de of the Parzen estimate p̂ = 1/N Σ_i G_σ(e − e_i), G_σ the isotropic D-dim Gaussian.

    ∫ p̂² = 1/N² Σ_ij G_{σ√2}(e_i − e_j), hence H₂ = T-MEE(σ√2) + (D/2)·log(4πσ²): unlike the loss it is a
    true (differential) entropy, comparable across σ and D, and negative for tightly clustered errors.

    Args:
      errors: (..., D). sigma: Parzen kernel width. where: (...) bool mask.
    """
    dim = jnp.shape(errors)[-1]
    return losses.tmee(errors, sigma=sigma * math.sqrt(2.0), where=where, method=method) + 0.5 * dim * jnp.log(
        4.0 * jnp.pi * sigma**2
    )


@functools.partial(jax.jit, static_argnames=("method",))
def information_potential(
    errors: jax.Array,
    *,
    sigma: float = 0.5,
    where: jax.Array | None = None,
    method: _pairwise.Method = "auto",
) -> jax.Array:
    """Z = Σ_ij exp(−‖e_i − e_j‖²/2σ²) over kept samples (the paper's information potential), N ≤ Z ≤ N²."""
    count = jnp.sum(jnp.ones(jnp.shape(errors)[:-1]) if where is None else jnp.asarray(where, bool))
    return jnp.square(count) * jnp.exp(-losses.tmee(errors, sigma=sigma, where=where, method=method))


@functools.partial(jax.jit, static_argnames=("method",))
def mee_force(
    errors: jax.Array,
    *,
    sigma: float = 0.5,
    where: jax.Array | None = None,
    method: _pairwise.Method = "auto",
) -> jax.Array:
    """F_i = −∇_{e_i} T-MEE = 2/(σ² Z) Σ_j k_ij (e_j − e_i) (Proposition 1): each error is pulled toward the
    errors similar to it. Returns (..., D), zero for dropped samples."""
    return -jax.grad(lambda e: losses.tmee(e, sigma=sigma, where=where, method=method))(errors)


@functools.partial(jax.jit, static_argnames=("method",))
def coupling_ratio(
    errors_a: jax.Array,
    errors_b: jax.Array,
    *,
    sigma: float = 0.5,
    where_a: jax.Array | None = None,
    where_b: jax.Array | None = None,
    method: _pairwise.Method = "auto",
) -> jax.Array:
    """R_B = 2 · (N_A/N_B) · k̄_AB / k̄_BB (Proposition 4): how strongly task A's errors pull on task B's.

    R_B ≫ 1: the minority task B is dominated by the majority A; R_B ≪ 1: the tasks evolve independently.
    Mean kernels are computed in log space, so the ratio is exact even when both means underflow.

    Args:
      errors_a: (..., D) errors of the majority task. errors_b: (..., D) errors of the minority task.
      where_a, where_b: (...) bool, the samples of each set to count (default all); N_A and N_B count the kept
        ones, so one array of errors with two disjoint masks gives the ratio inside a mixed batch.

    Returns:
      A scalar; NaN when either set keeps no sample.
    """
    a = jnp.reshape(errors_a, (-1, jnp.shape(errors_a)[-1]))
    b = jnp.reshape(errors_b, (-1, jnp.shape(errors_b)[-1]))
    keep_a = jnp.ones(a.shape[0], bool) if where_a is None else jnp.reshape(where_a, (-1,))
    keep_b = jnp.ones(b.shape[0], bool) if where_b is None else jnp.reshape(where_b, (-1,))
    a, b = jnp.where(keep_a[:, None], a, 0.0), jnp.where(keep_b[:, None], b, 0.0)
    log_keep_a = jnp.where(keep_a, 0.0, -jnp.inf).astype(a.dtype)
    log_keep_b = jnp.where(keep_b, 0.0, -jnp.inf).astype(b.dtype)
    n_a, n_b = jnp.sum(keep_a, dtype=a.dtype), jnp.sum(keep_b, dtype=b.dtype)
    log_mean_ab = _pairwise.log_kernel_sum(a, b, log_keep_a, log_keep_b, sigma, method=method) - jnp.log(n_a * n_b)
    log_mean_bb = _pairwise.log_kernel_sum(b, b, log_keep_b, log_keep_b, sigma, method=method) - 2.0 * jnp.log(n_b)
    ratio = 2.0 * (n_a / jnp.maximum(n_b, 1)) * jnp.exp(log_mean_ab - log_mean_bb)
    return jnp.where((n_a > 0) & (n_b > 0), ratio, jnp.nan)
