"""Batched episodes with ``lax.scan``: a policy drives a batch of environments for a fixed number of steps.

Finished episodes stay finished: once ``done``, an environment's state is frozen (later steps are computed and
discarded), so ``success`` and ``length`` are those at the end of each episode. The loop stops once every episode
of the batch is done; a recorded trajectory still has ``max_steps`` rows, the rows after the end holding the
frozen final states.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import Env, State


class RolloutResult(NamedTuple):
    """Per-episode ``success`` (N,) bool, ``length`` (N,) int32 (control steps until done) and
    ``invalid_actions`` (N,) int32 (actions with a NaN/inf, executed as no-ops); with ``record``,
    ``trajectory``: batch-major per-step arrays (N, max_steps, ...) — the cameras (``env.cameras``: ``image``, and
    ``wrist_image`` where the suite has one), ``state`` (the observation the action was chosen from), ``action``, ``active`` (the episode was still running at that step),
    and ``done``, ``success`` (after the step). Without ``record``, ``trajectory`` is None."""

    success: jax.Array
    length: jax.Array
    trajectory: dict | None = None
    invalid_actions: jax.Array | None = None


def spread_over_devices(batch):
    """``batch`` (a pytree of (N, ...) arrays) split along N over every device, when N divides evenly.

    A jitted rollout of a spread batch runs each device's share of the environments in parallel: on a CPU with one
    XLA host device per core (`envs.xla_cpu.configure_cpu`) that is one share per core. Otherwise (one device, or N
    not divisible) the batch is returned as it is.
    """
    devices = jax.devices()
    size = jax.tree.leaves(batch)[0].shape[0]
    if len(devices) == 1 or size % len(devices):
        return batch
    mesh = jax.sharding.Mesh(np.array(devices), ("envs",))
    return jax.device_put(batch, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("envs")))


def _freeze_finished(previous: State, stepped: State) -> State:
    return jax.tree.map(
        lambda old, new: jnp.where(previous.done.reshape(previous.done.shape + (1,) * (new.ndim - 1)), old, new),
        previous, stepped)


@functools.partial(jax.jit, static_argnames=("env", "policy", "max_steps", "record"))
def rollout(env: Env, policy, initial_states: State, max_steps: int, rng: jax.Array, record: bool = False,
            policy_carry=None) -> RolloutResult:
    """Run ``policy`` from the batched ``initial_states`` (N envs) for ``max_steps`` control steps.

    ``policy`` has ``init(num_envs) -> carry`` and ``step(carry, state, rng) -> (carry, actions (N, 7))``;
    ``policy_carry`` replaces ``policy.init(N)`` (e.g. to pass trained parameters as data, not constants).
    """
    num_envs = initial_states.done.shape[0]
    step_batch = jax.vmap(env.step)
    step_rngs = jax.random.split(rng, max_steps)

    def control_step(carry, step_rng):
        state, policy_carry = carry
        policy_carry, action = policy.step(policy_carry, state, step_rng)
        next_state = _freeze_finished(state, step_batch(state, action))
        trace = None
        if record:
            trace = dict(state.obs, action=action, active=~state.done, done=next_state.done,
                         success=next_state.info["success"])
        return (next_state, policy_carry), trace

    carry = (initial_states, policy.init(num_envs) if policy_carry is None else policy_carry)

    # Stop as soon as every episode is done: later steps would only repeat the frozen states.
    def unfinished(loop):
        t, (state, _), _ = loop
        return (t < max_steps) & ~jnp.all(state.done)

    def advance(loop):
        t, carry, buffer = loop
        carry, trace = control_step(carry, step_rngs[t])
        if record:
            buffer = jax.tree.map(lambda rows, row: rows.at[t].set(row), buffer, trace)
        return t + 1, carry, buffer

    buffer = None
    if record:
        shapes = jax.eval_shape(control_step, carry, step_rngs[0])[1]
        buffer = jax.tree.map(lambda x: jnp.zeros((max_steps, *x.shape), x.dtype), shapes)
    end, (final, _), buffer = jax.lax.while_loop(unfinished, advance, (jnp.zeros((), jnp.int32), carry, buffer))
    if not record:
        return RolloutResult(final.info["success"], final.info["step"], invalid_actions=final.info["invalid_actions"])
    # The steps after the loop ended record the frozen final states, as a full-length loop would (with zero
    # actions: what a policy would do in a finished episode is never used).
    frozen = dict(final.obs, action=jnp.zeros_like(buffer["action"][0]), active=jnp.zeros_like(final.done),
                  done=final.done, success=final.info["success"])
    after_end = jnp.arange(max_steps) >= end
    trajectory = jax.tree.map(
        lambda rows, row: jnp.swapaxes(jnp.where(after_end.reshape(-1, *([1] * row.ndim)), row[None], rows), 0, 1),
        buffer, frozen)
    return RolloutResult(final.info["success"], final.info["step"], trajectory, final.info["invalid_actions"])
