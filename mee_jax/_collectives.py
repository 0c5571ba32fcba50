"""Collectives for losses that every device computes identically over the global batch.

Under ``pmap``/``shard_map`` a loss of the *global* batch can be computed by all-gathering the per-device
errors and evaluating the same function on every device. JAX's built-in transpose of ``all_gather`` is a
reduce-scatter, which sums the (identical) cotangents of all devices and so hands each device ``n_devices``
times the true gradient. Because the value is replicated, the exact gradient of the global loss with respect
to a device's own errors is simply that device's slice of its own cotangent: these gathers differentiate that
way. A train step that uses them combines per-device parameter gradients with ``psum`` (each device holds one
addend of the chain rule), not ``pmean``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def gather_replicated(local: jax.Array, axis_name: str) -> jax.Array:
    """Concatenates ``local`` (n, ...) of every device along axis 0 → (n·devices, ...), in device order."""
    return jax.lax.all_gather(local, axis_name, tiled=True)


def _gather_fwd(local, axis_name):
    return gather_replicated(local, axis_name), None


def _gather_bwd(axis_name, _, cotangent):
    local_size = cotangent.shape[0] // jax.lax.axis_size(axis_name)
    start = jax.lax.axis_index(axis_name) * local_size
    return (jax.lax.dynamic_slice_in_dim(cotangent, start, local_size, axis=0),)


gather_replicated.defvjp(_gather_fwd, _gather_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def sum_replicated(local: jax.Array, axis_name: str) -> jax.Array:
    """``psum`` whose gradient w.r.t. each device's addend is the cotangent itself (replicated-value rule)."""
    return jax.lax.psum(local, axis_name)


def _sum_fwd(local, axis_name):
    return sum_replicated(local, axis_name), None


def _sum_bwd(axis_name, _, cotangent):
    return (cotangent,)


sum_replicated.defvjp(_sum_fwd, _sum_bwd)


def gather_mask(local: jax.Array, axis_name: str) -> jax.Array:
    """All-gathers a boolean mask (no gradient) along axis 0."""
    return jax.lax.all_gather(jnp.asarray(local), axis_name, tiled=True)
