"""A loss inside ``jax.shard_map``, for the tests that compare the global-batch loss on devices with one device."""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec

AXIS = "batch"


def sharded_value_and_grad(loss: Callable[[jax.Array, jax.Array], jax.Array], errors: np.ndarray,
                           where: np.ndarray, devices: int = 4) -> tuple[jax.Array, jax.Array]:
    """Every device's value and gradient of ``loss(errors, where)`` (called on the device's shard, with the
    collectives over :data:`AXIS`) with errors (N, D) and where (N,) split along N over the first ``devices``
    local devices: values (devices,), gradient (N, D)."""
    mesh = Mesh(np.array(jax.local_devices()[:devices]), (AXIS,))

    def per_shard(e, w):
        value, grad = jax.value_and_grad(lambda x: loss(x, w))(e)
        return value[None], grad

    split = PartitionSpec(AXIS)
    sharded = jax.shard_map(per_shard, mesh=mesh, in_specs=(split, split), out_specs=(split, split))
    return jax.jit(sharded)(errors, where)
