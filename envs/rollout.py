"""Batched episodes with ``lax.scan``: a policy drives a batch of environments for a fixed number of steps.

Finished episodes stay finished: once ``done``, an environment's state is frozen (later steps are computed and
discarded), so ``success`` and ``length`` are those at the end of each episode. Without ``record`` the loop
stops early once every episode of the batch is done.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.core import Env, State


class RolloutResult(NamedTuple):
    """Per-episode ``success`` (N,) bool and ``length`` (N,) int32 (control steps until done); with ``record``,
    ``trajectory``: batch-major per-step arrays (N, max_steps, ...) — ``image``, ``wrist_image``, ``state`` (the
    observation the action was chosen from), ``action``, ``active`` (the episode was still running at that step),
    and ``done``, ``success`` (after the step). Without ``record``, ``trajectory`` is None."""

    success: jax.Array
    length: jax.Array
    trajectory: dict | None = None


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
    if record:
        (final, _), trajectory = jax.lax.scan(control_step, carry, step_rngs)
        trajectory = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trajectory)
        return RolloutResult(final.info["success"], final.info["step"], trajectory)
    # Without a trajectory to record, stop as soon as every episode is done (same result as the full scan).
    def unfinished(loop):
        t, (state, _) = loop
        return (t < max_steps) & ~jnp.all(state.done)

    def advance(loop):
        t, carry = loop
        return t + 1, control_step(carry, step_rngs[t])[0]

    _, (final, _) = jax.lax.while_loop(unfinished, advance, (jnp.zeros((), jnp.int32), carry))
    return RolloutResult(final.info["success"], final.info["step"])
