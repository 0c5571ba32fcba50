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
    method: _pairwise.Method = "auto",
) -> jax.Array:
    """R_B = 2 · (N_A/N_B) · k̄_AB / k̄_BB (Proposition 4): how strongly task A's errors pull on task B's.

    R_B ≫ 1: the minority task B is dominated by the majority A; R_B ≪ 1: the tasks evolve independently.
    Mean kernels are computed in log space, so the ratio is exact even when both means underflow.

    Args:
      errors_a: (N_A, D) errors of the majority task. errors_b: (N_B, D) errors of the minority task.
    """
    a = jnp.reshape(errors_a, (-1, jnp.shape(errors_a)[-1]))
    b = jnp.reshape(errors_b, (-1, jnp.shape(errors_b)[-1]))
    n_a, n_b = a.shape[0], b.shape[0]
    log_mean_ab = _pairwise.log_kernel_sum(
        a, b, jnp.zeros(n_a), jnp.zeros(n_b), sigma, method=method
    ) - math.log(n_a * n_b)
    log_mean_bb = _pairwise.log_kernel_sum(
        b, b, jnp.zeros(n_b), jnp.zeros(n_b), sigma, method=method
    ) - 2.0 * math.log(n_b)
    return 2.0 * (n_a / n_b) * jnp.exp(log_mean_ab - log_mean_bb)
