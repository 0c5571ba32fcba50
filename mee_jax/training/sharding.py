"""The device mesh of data-parallel training and where each input of a step lives on it.

The training loop runs the per-device step (:func:`mee_jax.training.step.train_step_fn`) as one ``jax.jit``
program over a one-axis :class:`jax.sharding.Mesh` with ``jax.shard_map``: the train state and the step key
replicated on every device, the batch split along its leading (window) axis. Arrays keep their global shapes
(no leading device axis, unlike ``pmap``), so a checkpoint saves and restores the same host arrays whatever
the number of devices.

Nothing here computes at import (docs/architecture.md: XLA reads its flags when the first computation starts).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# The name of the data-parallel axis: the mesh's only axis, and the axis_name of the step's collectives.
AXIS = "batch"


def data_mesh(devices: Sequence[jax.Device] | None = None, axis_name: str = AXIS) -> Mesh:
    """A one-axis mesh over ``devices`` (default: this process's local devices, as the pmapped step used)."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise ValueError("a mesh needs at least one device")
    return Mesh(np.array(devices), (axis_name,))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (the train state, the step key, the metrics)."""
    return NamedSharding(mesh, PartitionSpec())


def split_batch(mesh: Mesh) -> NamedSharding:
    """Each device holds 1/n of the leading axis (B windows → B/n per device, in device order)."""
    return NamedSharding(mesh, PartitionSpec(*mesh.axis_names))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """``tree`` (host or device arrays) copied to every device of ``mesh``."""
    return jax.device_put(tree, replicated(mesh))


def shard_batch(batch: dict[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
    """A batch of (B, ...) arrays split along B over ``mesh``; refuses a B that does not split evenly."""
    size = len(next(iter(batch.values())))
    if size % mesh.size:
        raise ValueError(f"batch of {size} windows does not split evenly over {mesh.size} devices")
    return jax.device_put(batch, split_batch(mesh))


def place_for_evaluation(batch: dict[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
    """A batch split over ``mesh`` when its size allows it, else replicated (a held-out batch need not be a
    multiple of the device count); either way a program jitted on it runs on the mesh's devices."""
    size = len(next(iter(batch.values())))
    return jax.device_put(batch, split_batch(mesh) if size % mesh.size == 0 else replicated(mesh))


def shard_step(step: Callable, mesh: Mesh, *, donate_state: bool = True) -> Callable:
    """``step(state, batch, key) -> (state, metrics)`` (per device, collectives over the mesh's axis) as one
    jitted program over ``mesh``: state and key replicated, the batch split along its leading axis, the new
    state and the metrics replicated (the step computes them identically on every device), the state donated.

    ``check_vma=False``: the step is written for ``pmap``'s semantics, where a collective's transpose is the
    one the code spells out (``psum`` of the per-device parameter gradients, :mod:`mee_jax._collectives`'
    replicated-value rules). With JAX's varying-manual-axes typing on, the gradient of a replicated parameter
    would already be summed over devices and the step's own ``psum`` would count it n times. ``jax.pmap`` of
    JAX 0.10 is itself built on ``shard_map`` with ``check_vma=False``, so the two run the same program.
    """
    axis = mesh.axis_names
    mapped = jax.shard_map(
        step,
        mesh=mesh,
        in_specs=(PartitionSpec(), PartitionSpec(*axis), PartitionSpec()),
        out_specs=(PartitionSpec(), PartitionSpec()),
        check_vma=False,
    )
    return jax.jit(
        mapped,
        in_shardings=(replicated(mesh), split_batch(mesh), replicated(mesh)),
        out_shardings=(replicated(mesh), replicated(mesh)),
        donate_argnums=(0,) if donate_state else (),
    )
