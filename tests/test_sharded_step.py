"""pmap, shard_map and one device take the same train step (mee_jax.training.step, .sharding).

The per-device step (``train_step_fn``) is run three ways on the same global batch: ``pmap`` over one device
(the reference), ``pmap`` over two, and the training loop's ``jax.jit`` + ``shard_map`` over a mesh of two (and of
one). Losses, gradient norms, the entropy and coupling diagnostics and the parameters after two steps agree to
float tolerance. The conftest starts four CPU devices; the tests use the first two (the project's 2-core CPU).
"""

import dataclasses
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import jax_utils

from mee_jax.batch import synthetic_batch
from mee_jax.data.loader import split_for_devices
from mee_jax.losses import Objective
from mee_jax.models import make_policy
from mee_jax.training import sharding
from mee_jax.training.step import (
    StepOptions,
    init_state,
    make_sharded_train_step,
    make_train_step,
    train_step_fn,
)

TERMS = ("loss", "mse", "mee", "grad_norm", "error_entropy", "coupling_ratio")


@dataclasses.dataclass(frozen=True)
class LinearPolicy:
    """A stand-in policy for a fast test: chunks linear in the proprioception, errors (B, T, K, D) against the
    batch's actions (what the train step needs of a policy: ``init`` and ``errors``)."""

    chunk: int
    action_dim: int

    def init(self, rng: jax.Array, batch: dict) -> dict:
        state_dim = batch["state"].shape[-1]
        return {"w": 0.3 * jax.random.normal(rng, (state_dim, self.chunk, self.action_dim)),
                "b": jnp.zeros((self.chunk, self.action_dim))}

    def errors(self, params: dict, batch: dict, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        chunks = jnp.einsum("bts,skd->btkd", batch["state"], params["w"]) + params["b"]
        return chunks - batch["actions"], batch["action_mask"]


def _policy(name: str):
    if name == "linear":
        return LinearPolicy(chunk=4, action_dim=7)
    return make_policy(name, "tiny", image_size=16)


def _two_steps(step, state, batch, key, place):
    """Two steps of ``step`` from ``state``; the parameters and metrics after them, as host arrays of global
    shape (device 0's copy of a pmapped value)."""
    state, batch, key = place(state, batch, key)
    for _ in range(2):
        state, metrics = step(state, batch, key)
    return jax.device_get((state.params, metrics))


@pytest.mark.parametrize("name", ["linear", pytest.param("bc_transformer", marks=pytest.mark.slow)])
@pytest.mark.usefixtures("fast_compile")  # compile-bound
def test_pmap_shard_map_and_one_device_take_the_same_step(name):
    policy = _policy(name)
    batch = synthetic_batch(0, batch_size=8, history=2, chunk=4, image_size=16)
    batch["task_id"] = np.array([0, 1, 2, 0, 1, 2, 0, 0], np.int32)  # majority tasks (0, 1) in both halves
    # Plain SGD: the update is linear in the gradient, so float reassociation across devices stays small.
    optimizer = optax.sgd(0.1)
    # On the host: each run places its own copy (a step donates its state, and putting an array on a one-device
    # mesh it already lives on may not copy it).
    state = jax.device_get(init_state(policy, optimizer, jax.random.key(0), batch))
    objective = Objective(loss="tmee", alpha=0.5, warmup_fraction=0.0)
    args = (policy, optimizer, objective, StepOptions(10, lambda s: 0.1, 1, coupling_tasks=(0, 1)))
    key = jax.random.key(1)
    one, two = jax.local_devices()[:1], jax.local_devices()[:2]
    assert len(two) == 2, "the conftest starts several host devices"

    def pmapped(devices):
        def place(state, batch, key):
            return (jax_utils.replicate(state, devices), split_for_devices(batch, len(devices)),
                    jax_utils.replicate(key, devices))
        params, metrics = _two_steps(make_train_step(*args, devices=devices), state, batch, key, place)
        for term in TERMS:  # every device computed the same global statistics
            np.testing.assert_array_equal(metrics[term], np.full(len(devices), metrics[term][0]), err_msg=term)
        return jax.tree.map(lambda x: x[0], (params, metrics))

    def sharded(devices):
        mesh = sharding.data_mesh(devices)

        def place(state, batch, key):
            return sharding.replicate(state, mesh), sharding.shard_batch(batch, mesh), sharding.replicate(key, mesh)
        return _two_steps(make_sharded_train_step(*args, mesh=mesh), state, batch, key, place)

    reference_params, reference = pmapped(one)
    for label, (params, metrics) in {"pmap, 2 devices": pmapped(two), "shard_map, 2 devices": sharded(two),
                                     "shard_map, 1 device": sharded(one)}.items():
        for term in TERMS:
            np.testing.assert_allclose(metrics[term], reference[term], rtol=2e-5, err_msg=f"{label}: {term}")
        for got, expected in zip(jax.tree.leaves(params), jax.tree.leaves(reference_params)):
            np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-6, err_msg=label)
    assert np.isfinite(reference["coupling_ratio"]) and reference["mee"] != 0


def test_the_sharded_step_keeps_global_shapes_and_replicates_the_state():
    policy = LinearPolicy(chunk=2, action_dim=3)
    batch = synthetic_batch(1, batch_size=4, history=2, chunk=2, image_size=8)
    batch["actions"] = batch["actions"][..., :3]
    optimizer = optax.adam(1e-2)
    state = init_state(policy, optimizer, jax.random.key(0), batch)
    mesh = sharding.data_mesh(jax.local_devices()[:2])
    step = make_sharded_train_step(policy, optimizer, Objective(loss="mse"), StepOptions(5, lambda s: 1e-2, 1),
                                   mesh=mesh)
    # Host arrays are placed by the program itself; the state is donated, so it is put on the mesh first.
    new_state, metrics = step(sharding.replicate(state, mesh), batch, jax.random.key(2))
    assert all(value.shape == () for value in metrics.values())
    for new, old in zip(jax.tree.leaves(new_state), jax.tree.leaves(state)):
        assert new.shape == old.shape and new.sharding.is_fully_replicated
        assert new.sharding.device_set == set(mesh.devices.flat)
    assert int(new_state.step) == 1
    with pytest.raises(ValueError, match="does not split evenly over 2 devices"):
        sharding.shard_batch({k: v[:3] for k, v in batch.items()}, mesh)


def test_make_sharded_train_step_has_the_parameters_of_train_step_fn_but_a_mesh_for_the_axis():
    made, per_device = inspect.signature(make_sharded_train_step), inspect.signature(train_step_fn)
    expected = [name for name in per_device.parameters if name != "axis_name"]
    assert list(made.parameters) == [*expected, "mesh"]
    for name in expected:
        assert made.parameters[name].default == per_device.parameters[name].default
    assert made.parameters["mesh"].kind is inspect.Parameter.KEYWORD_ONLY
